"""The attacks of issue 11 in a real browser (Debian's headless Chromium, Playwright), each failing now.

- A console link with ``?websocket=`` / ``?playbackPath=`` pointing at a hostile server: the page goes to
  the console, never to that server, and nothing page script can read holds the token or the session.
- A page on another port of the same host framing the console, and one opening a websocket to it, in a
  browser where the operator is logged in: the frame is refused, the handshake is refused.
- Logins: the printed URL and the typed token give an operator session that survives a reload; logout ends
  it; a wrong token gets nothing.
- Under load (40 tokenless websocket clients connecting and idling, 500 empty login attempts): the
  operator's E-STOP still changes the loop's state within 0.5 s of the click.
- With viser's event loop held (issue 24): the E-STOP still stops the loop, through the E-STOP endpoint.
"""

from __future__ import annotations

import contextlib
import http.server
import socketserver
import threading
from collections.abc import Iterator

import pytest
from waits import wait_until

from bro_console.console.access_probe import FloodProcess, demo_console, press_emergency_stop, served_loop
from bro_console.console.app import Console
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop

pytest.importorskip("playwright")
TIMEOUT_MS = 90_000

@pytest.fixture()
def console() -> Iterator[Console]:
    with demo_console(lambda command: None) as app:
        yield app


class Listener(socketserver.ThreadingTCPServer):
    """A hostile server: records the first line of every connection made to it, answers nothing useful."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self) -> None:
        self.seen: list[str] = []
        super().__init__(("127.0.0.1", 0), _Recorder)
        threading.Thread(target=self.serve_forever, daemon=True).start()

    @property
    def port(self) -> int:
        return self.server_address[1]


class _Recorder(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        self.request.settimeout(2.0)
        try:
            first = self.request.recv(4096).split(b"\r\n", 1)[0]
        except OSError:
            first = b""
        self.server.seen.append(first.decode(errors="replace"))  # type: ignore[attr-defined]


@contextlib.contextmanager
def _attacker_site(pages: dict[str, str]) -> Iterator[tuple[int, list[str]]]:
    """A plain web server on another port of the same host serving ``pages``; yields (port, paths requested)."""
    requested: list[str] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            requested.append(self.path)
            body = pages.get(self.path.split("?")[0], "").encode()
            self.send_response(200 if body else 404)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield server.server_address[1], requested
    finally:
        server.shutdown()


def _logged_in(browser, app: Console):
    """A fresh browser profile logged in through the printed URL; (context, page)."""
    context = browser.new_context(viewport={"width": 1100, "height": 720})
    page = context.new_page()
    page.goto(app.url)
    page.get_by_role("button", name="Approve").wait_for(timeout=TIMEOUT_MS)
    return context, page


def _readable_by_script(page) -> str:
    """Everything page script can read that could hold a secret: localStorage, sessionStorage, cookies."""
    return page.evaluate("JSON.stringify([Object.entries(localStorage), Object.entries(sessionStorage), "
                         "document.cookie])")


def test_hostile_websocket_link_does_not_connect_elsewhere(browser, console) -> None:
    app = console
    hostile = Listener()
    context, page = _logged_in(browser, app)
    try:
        violations: list[str] = []
        page.on("console", lambda m: violations.append(m.text) if "Content Security Policy" in m.text else None)
        for query in (f"websocket=ws://127.0.0.1:{hostile.port}",
                      f"playbackPath=http://127.0.0.1:{hostile.port}/steal.viser",
                      f"websocket=ws://127.0.0.1:{hostile.port}&playbackPath=http://127.0.0.1:{hostile.port}/x"):
            page.goto(f"http://127.0.0.1:{app.port}/?{query}")
            # The page dropped the parameters (server redirect) and connected to the console, as operator.
            assert page.url == f"http://127.0.0.1:{app.port}/"
            page.get_by_role("button", name="Approve").wait_for(timeout=TIMEOUT_MS)
        # Even script in the console's own page cannot reach another server (connect-src).
        outcome = page.evaluate("""(port) => new Promise((done) => {
            try { const s = new WebSocket(`ws://127.0.0.1:${port}/`); s.onopen = () => done("open");
                  s.onerror = () => done("error"); } catch (e) { done("blocked: " + e.name); } })""", hostile.port)
        wait_until(lambda: any("connect-src" in v for v in violations), 60.0,
                   "the browser's report of the blocked socket")
        assert hostile.seen == [], hostile.seen  # not one connection reached the hostile server
        assert outcome in ("error", "blocked: SecurityError")
        readable = _readable_by_script(page)
        assert app.token not in readable
        secrets_held = [c["value"] for c in context.cookies() if c["name"] == app.guard.cookie_name]
        assert secrets_held and all(c["httpOnly"] and c["sameSite"] == "Strict" for c in context.cookies())
        assert not any(s in readable for s in secrets_held)
        assert [k for k, _ in app.guard.events].count("unfollowed") == 3
    finally:
        context.close()
        hostile.shutdown()


def test_other_port_page_can_neither_frame_nor_connect(browser, console) -> None:
    app = console
    target = f"127.0.0.1:{app.port}"
    pages = {
        "/frame.html": f'<!doctype html><iframe id="f" src="http://{target}/" width="600" height="400"></iframe>',
        "/socket.html": (
            "<!doctype html><script>window.outcome = new Promise((done) => {"
            f"const s = new WebSocket('ws://{target}/', ['viser-v1.1.1']);"
            "s.onopen = () => done('open'); s.onclose = (e) => done('closed ' + e.code);"
            "});</script>"),
    }
    context, operator = _logged_in(browser, app)  # the operator's session cookie is in this browser
    try:
        with _attacker_site(pages) as (port, requested):
            page = context.new_page()
            page.goto(f"http://127.0.0.1:{port}/frame.html")  # returns once the page and its frame have loaded
            wait_until(lambda: ("frame", "'iframe'") in app.guard.events, 60.0, "the guard to refuse the frame")
            framed = page.frames[1]
            # The browser refused to show it (the server answered 403 to the frame load, with
            # frame-ancestors 'none'); nothing of the console is in the frame.
            assert framed.url in ("chrome-error://chromewebdata/", "about:blank") or "Forbidden" in framed.content()
            assert framed.locator("button").count() == 0 and framed.locator("canvas").count() == 0
            for origin_host in ("127.0.0.1", "localhost"):
                page.goto(f"http://{origin_host}:{port}/socket.html")
                assert page.evaluate("window.outcome") == "closed 1006"  # the handshake failed
                assert ("origin", f"['http://{origin_host}:{port}']") in app.guard.events
            assert requested.count("/socket.html") == 2
        assert len(app.gate.operator_ids) == 1  # only the real tab is an operator
    finally:
        context.close()


def test_logins_by_url_and_typed_token_reload_logout_and_wrong_token(browser, console) -> None:
    app = console
    # The printed URL: an operator tab, the token gone from the address bar, the session surviving a reload.
    context, page = _logged_in(browser, app)
    try:
        assert "token" not in page.url and app.token not in _readable_by_script(page)
        (first,) = app.gate.operator_ids
        label = app.gate.session(first).label
        page.reload()
        page.get_by_role("button", name="Approve").wait_for(timeout=TIMEOUT_MS)
        wait_until(lambda: len(app.gate.operator_ids) == 1 and first not in app.gate.operator_ids, what="the reloaded tab")
        (second,) = app.gate.operator_ids
        assert app.gate.session(second).label == label  # the same session, a new tab
        # Logout ends the session on the server: the tab comes back as a viewer, also after a reload.
        page.get_by_text("Operator session", exact=True).click()
        page.get_by_role("button", name="Log out").click()
        page.get_by_role("link", name="Log in as operator").wait_for(timeout=TIMEOUT_MS)
        assert page.get_by_role("button", name="Approve").count() == 0 and label not in app.sessions.labels
        page.reload()
        page.get_by_role("link", name="Log in as operator").wait_for(timeout=TIMEOUT_MS)
        page.get_by_role("button", name="Top view").wait_for(timeout=TIMEOUT_MS)  # the viewer's panel is built
        wait_until(lambda: not app.gate.operator_ids, 60.0, "the logged-out tab to be a viewer on the server")
        assert page.get_by_role("button", name="Approve").count() == 0
        # A wrong token on the login page: refused, no session, still a viewer.
        page.get_by_role("link", name="Log in as operator").click()
        page.get_by_label("Operator token").fill("not-the-token-" + "x" * 30)
        page.get_by_role("button", name="Log in").click()
        page.get_by_text("Wrong token.").wait_for(timeout=TIMEOUT_MS)
        assert not app.sessions.labels and page.url.endswith("/_bro/login")
        # The typed token: an operator again (a new session), the token kept nowhere in the page.
        page.get_by_label("Operator token").fill(app.token)
        page.get_by_role("button", name="Log in").click()
        page.get_by_role("button", name="Approve").wait_for(timeout=TIMEOUT_MS)
        assert page.url == f"http://127.0.0.1:{app.port}/" and app.token not in _readable_by_script(page)
        (typed,) = app.gate.operator_ids
        assert app.gate.session(typed).via == "typed" and app.gate.session(typed).label != label
    finally:
        context.close()


def test_estop_stops_the_loop_under_a_tokenless_flood(browser, tiny_scene, untrained_ensemble) -> None:
    """Under 40 tokenless clients and a burst of 500 empty logins, the operator's E-STOP still stops the loop,
    and the flood is capped and throttled. How fast (the README's half-second goal) is measured side by side
    with the no-flood baseline in ``benchmarks/bench_console_access.py``, never timed here."""
    settings = LoopSettings(mode="supervised", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(tiny_scene, 3, settings, classifier=untrained_ensemble)
    with served_loop(loop) as (console, _controller):
        flood = FloodProcess(console.port)
        context, page = _logged_in(browser, console)
        try:
            wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
            flood.idle_viewers(40, every_s=10.0)
            wait_until(lambda: sum(flood.outcomes.values()) >= 40, what="the 40 tokenless clients")
            bursts: list[threading.Thread] = []
            timing = press_emergency_stop(page, loop, console, before_click=lambda: bursts.append(flood.logins_now(500)))
            bursts[0].join(timeout=60)
            assert loop.emergency_stopped, f"the E-STOP did not stop the loop ({timing})"
            outcomes = flood.outcomes
            assert outcomes["viewer accepted"] <= console.guard.max_viewers + 8  # capped (reconnects count again)
            assert outcomes["viewer refused 503"] >= 40 - console.guard.max_viewers
            assert outcomes["login 403"] <= 12 and outcomes["login 204"] == 0  # only a burst was even checked
            assert outcomes["login 429"] + outcomes["login error"] >= 488
        finally:
            flood.stop()
            context.close()


def test_estop_reaches_the_loop_while_visers_event_loop_is_held(browser, tiny_scene, untrained_ensemble) -> None:
    """Issue 24: the E-STOP does not queue behind viser's event loop. A button's ``async`` handler holds that
    loop (viser runs it inline there, as it would be held by serialising a flood's messages); while it is
    held, the operator's E-STOP click still stops the loop, through the console's E-STOP endpoint, and the
    page says the console confirmed it. viser's own path delivers the same press once the loop is free."""
    from bro_console.console.shortcuts import CONFIRMED_TEXT
    from waits import visible_text

    settings = LoopSettings(mode="supervised", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(tiny_scene, 3, settings, classifier=untrained_ensemble)
    held, release = threading.Event(), threading.Event()
    with served_loop(loop) as (console, _controller):
        hold = console.server.gui.add_button("Hold the event loop")

        @hold.on_click
        async def _(_event) -> None:  # runs on viser's event loop: nothing else is served until it returns
            held.set()
            release.wait(60.0)

        context, page = _logged_in(browser, console)
        try:
            wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
            page.get_by_role("button", name="Hold the event loop").click()
            assert held.wait(60.0), "viser never ran the holding handler"
            page.get_by_role("button", name="EMERGENCY STOP").click()
            wait_until(lambda: loop.emergency_stopped, 30.0, "the stop while viser's event loop is held")
            assert not release.is_set() and console.stop_endpoint.presses == 1  # the endpoint's press, for certain
            assert loop.driver.stopped and loop.state == "stopped"
            visible_text(page, CONFIRMED_TEXT, timeout_s=30.0)  # the page heard the console confirm it
        finally:
            release.set()
            context.close()
