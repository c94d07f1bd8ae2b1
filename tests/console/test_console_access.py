"""The console's front door without a browser: sessions, the HTTP routes, websocket handshakes, raw and bad
messages from tokenless clients, the E-STOP line with viser's worker pool saturated, no growth per connection.
(The same attacks in Chromium: test_console_access_browser.py.)"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import threading
import time

import pytest
import websockets

from bro_console.console import web_guard
from bro_console.console.access import SessionRegistry, TokenBucket
from bro_console.console.access_probe import CAMERA, connect, demo_console, encode, http_get, login_cookie, until_closed
from bro_console.console.app import Console
from bro_console.console.web_guard import control_id
from bro_console.loop import commands as oc
from waits import taken_until, wait_until


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture()
def console():
    commands: queue.Queue = queue.Queue()
    with demo_console(commands.put, max_viewers=3, viewer_admissions=(1000.0, 1000.0)) as app:
        yield app, commands


def _refused(port, **kwargs) -> int:
    async def attempt() -> int:
        try:
            connection = await connect(port, register=False, **kwargs)
        except websockets.InvalidStatus as refused:
            return refused.response.status_code
        await connection.close()
        return 101
    return asyncio.run(attempt())


def test_sessions_expire_end_and_rate_limit() -> None:
    clock = Clock()
    registry = SessionRegistry("t" * 43, ttl_s=60.0, max_sessions=2, clock=clock)
    assert registry.login("t" * 42, via="url") is None and registry.login("", via="typed") is None
    first, secret = registry.login(f" {'t' * 43}\n", via="url")
    assert registry.lookup(secret) == first and registry.lookup(secret + "x") is None
    assert first.label.startswith("op-") and first.label not in secret and "t" * 43 not in secret
    clock.t += 59.0
    assert registry.is_live(first.label)
    clock.t += 1.0
    assert registry.lookup(secret) is None and not registry.is_live(first.label)  # server-side expiry
    second, s2 = registry.login("t" * 43, via="typed")
    assert registry.end(second.label) and registry.lookup(s2) is None and not registry.end(second.label)
    a, sa = registry.login("t" * 43, via="url")
    registry.login("t" * 43, via="url")
    registry.login("t" * 43, via="url")
    assert registry.lookup(sa) is None  # only the newest max_sessions are kept
    bucket = TokenBucket(3, 1.0, clock=clock)
    assert [bucket.take() for _ in range(5)] == [True, True, True, False, False]
    assert bucket.wait_s() == pytest.approx(1.0)
    clock.t += 1.0
    assert bucket.take() and not bucket.take()


def test_http_login_page_headers_and_redirects(console) -> None:
    app, _ = console
    port = app.port
    status, headers, body = http_get(port, "/")
    policy = headers["Content-Security-Policy"]
    assert status == 200 and b"<script" in body
    # The page may send to its own origin and to the console's E-STOP endpoint, nowhere else.
    assert (f"connect-src 'self' ws://127.0.0.1:{port} http://127.0.0.1:{app.stop_endpoint.port} data: blob:"
            in policy and "frame-ancestors 'none'" in policy)
    assert f'<meta name="bro-estop-port" content="{app.stop_endpoint.port}">'.encode() in body
    assert "'unsafe-inline'" not in policy.split("script-src")[1].split(";")[0]  # no inline handlers run
    assert headers["X-Frame-Options"] == "DENY" and headers["Cache-Control"] == "no-store"
    # The printed URL: a session cookie that page script cannot read, and the token leaves the address bar.
    status, headers, _ = http_get(port, f"/?token={app.token}&hideViserLogo")
    cookie = headers["Set-Cookie"]
    assert status == 303 and headers["Location"] == "/?hideViserLogo="
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and app.token not in cookie
    status, headers, _ = http_get(port, "/?token=" + "x" * 43)
    assert status == 303 and headers["Location"] == "/_bro/login?m=wrong" and headers["Set-Cookie"] is None
    # The login page's request: the token in a header, same origin only.
    assert http_get(port, "/_bro/session", {"X-Bro-Token": app.token})[0] == 204
    assert http_get(port, "/_bro/session", {"X-Bro-Token": app.token, "Sec-Fetch-Site": "cross-site"})[0] == 403
    assert http_get(port, "/_bro/session", {"X-Bro-Token": "nope"})[0] == 403
    status, headers, body = http_get(port, "/_bro/login?m=<script>")
    assert status == 200 and b"<script>" not in body.split(b"<main>")[1].split(b"</main>")[0]
    assert "script-src 'self'" in headers["Content-Security-Policy"]
    # ?websocket= / ?playbackPath= are redirected away before viser's page can read them.
    status, headers, _ = http_get(port, "/?websocket=ws://127.0.0.1:1&playbackPath=http://x/a.viser&darkMode")
    assert status == 303 and headers["Location"] == "/?darkMode="
    # DNS rebinding (a foreign Host) and page loads into frames are refused.
    assert http_get(port, "/", {"Host": f"evil.example:{port}"})[0] == 403
    assert http_get(port, "/", {"Host": f"localhost:{port}"})[0] == 200
    assert http_get(port, "/", {"Sec-Fetch-Dest": "iframe"})[0] == 403
    assert http_get(port, "/../../etc/passwd")[0] == 404
    assert app.token not in repr(list(app.guard.events))


def test_login_attempts_are_rate_limited(console) -> None:
    app, _ = console
    clock = Clock()
    app.guard.limit_logins(TokenBucket(10, 1.0, clock=clock))  # the console's limit, on a clock of the test's
    statuses = [http_get(app.port, "/_bro/session", {"X-Bro-Token": ""})[0] for _ in range(30)]
    assert statuses == [403] * 10 + [429] * 20  # a burst of 10, then 1 per second, all sources together
    status, headers, _ = http_get(app.port, f"/?token={app.token}")
    assert status == 303 and headers["Location"] == "/_bro/login?m=busy" and not app.sessions.labels
    clock.t += 1.0
    status, headers, _ = http_get(app.port, f"/?token={app.token}")
    assert status == 303 and headers["Location"] == "/" and len(app.sessions.labels) == 1


def test_websocket_handshakes_origin_subprotocol_and_viewer_cap(console) -> None:
    app, _ = console
    port = app.port
    assert _refused(port, origin=None) == 403
    assert _refused(port, origin="http://127.0.0.1:1") == 403  # another port of the same host
    assert _refused(port, origin=f"http://localhost:{port}") == 403  # not the origin the socket is for
    assert _refused(port, origin="null") == 403  # a sandboxed or file:// page
    assert _refused(port, subprotocol=False) == 400
    kinds = [kind for kind, _ in app.guard.events]
    assert kinds.count("origin") == 4 and "subprotocol" in kinds

    async def viewers() -> list:
        held = [await connect(port, register=False) for _ in range(3)]
        try:
            with pytest.raises(websockets.InvalidStatus) as full:
                await connect(port, register=False)
            assert full.value.response.status_code == 503
            cookie = login_cookie(port, app.token)  # operators do not count against the viewer cap
            operator = await connect(port, cookie=cookie, register=False)
            await operator.close()
        finally:
            for c in held:
                await c.close()
        wait_until(lambda: app.guard.connection_tables()["viewer_connections"] == 0, 60.0, "the closed viewers' places to be freed")
        again = await connect(port, register=False)  # a closed viewer frees its place
        await again.close()
        return held

    asyncio.run(viewers())


def test_no_viewers_admits_only_sessions() -> None:
    with demo_console(queue.Queue().put, viewers=False) as app:
        status, headers, _ = http_get(app.port, "/")
        assert status == 303 and headers["Location"] == "/_bro/login?m=required"
        assert _refused(app.port) == 403
        cookie = login_cookie(app.port, app.token)
        assert http_get(app.port, "/", {"Cookie": cookie})[0] == 200
        assert _refused(app.port, cookie=cookie) == 101


def _panel_uuids(app: Console, client_id: int) -> dict[str, str]:
    panel = app.operator_panel(client_id)
    assert panel is not None
    return {"emergency_stop": control_id(panel.emergency_stop), "approve": control_id(panel.approve),
            "skip": control_id(panel.skip), "pause": control_id(panel.pause)}


async def _operator(app: Console):
    """An operator's raw connection (the session cookie in its handshake), once its panel is built;
    (connection, client id)."""
    connection = await connect(app.port, cookie=login_cookie(app.port, app.token))
    (operator_id,) = wait_until(lambda: app.gate.operator_ids, what="the operator panel")
    wait_until(lambda: app.operator_panel(operator_id) is not None, what="the operator panel")
    return connection, operator_id


def _commands_until_pause(commands: queue.Queue) -> list:
    """Every command received up to a Pause the operator sent last (excluded): messages handled before the
    Pause reached the loop's queue before it."""
    return taken_until(commands, lambda c: isinstance(c, oc.Pause), "the operator's Pause")[:-1]


def test_tokenless_raw_messages_change_nothing_and_cost_a_viewer_its_connection(console) -> None:
    app, commands = console
    port = app.port

    async def attack() -> tuple[int | None, int]:
        operator, operator_id = await _operator(app)
        uuids = _panel_uuids(app, operator_id)
        viewer = await connect(port)
        messages = [encode("GuiUpdateMessage", uuid=uuid, updates={"value": True}) for uuid in uuids.values()]
        messages += [encode("SceneNodeClickMessage", name="/tissue", instance_index=None, ray_origin=(0.0, 0.0, 1.0),
                            ray_direction=(0.0, 0.0, -1.0), screen_pos=(0.5, 0.5), modifier=None),
                     encode("ShareUrlRequest")]
        sent = 0
        try:
            with contextlib.suppress(websockets.ConnectionClosed):
                for _ in range(5):
                    for message in messages:  # the operator's controls by their ids, a click, a share request
                        await viewer.send(message)
                        sent += 1
            code = await until_closed(viewer)
            await operator.send(encode("GuiUpdateMessage", uuid=uuids["pause"], updates={"value": True}))
        finally:
            await viewer.close()
            await operator.close()
        return code, sent

    code, sent = asyncio.run(attack())
    assert sent > 20 and code == web_guard.CLOSE_VIEWER_BUDGET  # disconnected once past its budget
    assert _commands_until_pause(commands) == []  # nothing reached the loop before the operator's Pause
    assert [k for k, _ in app.guard.events].count("viewer-budget") == 1


def test_bad_and_huge_messages_close_only_the_sender_with_one_log_line(console, caplog, monkeypatch) -> None:
    app, _ = console
    port = app.port
    monkeypatch.setattr(web_guard, "LINES", web_guard.RateLimitedLog(web_guard.LOG, lines=5, window_s=60.0))
    caplog.set_level(logging.WARNING)

    async def send_bad() -> list:
        codes = []
        bystander = await connect(port, cookie=login_cookie(port, app.token))
        for payload in [b"\x00garbage", "text frame", encode("GuiUpdateMessage", uuid=5),
                        encode("NoSuchMessage")] * 3:
            connection = await connect(port, register=False)
            await connection.send(payload)
            codes.append(await until_closed(connection))
        huge = await connect(port, register=False)
        with contextlib.suppress(websockets.ConnectionClosed):
            await huge.send(b"\x00" * (50 * 1024 * 1024 + 16))
        codes.append(await until_closed(huge))
        await bystander.send(CAMERA)  # the other connection is untouched
        assert bystander.state is websockets.State.OPEN
        await bystander.close()
        return codes

    codes = asyncio.run(send_bad())
    assert codes[:12] == [1011] * 12 and codes[12] == 1009
    ours = [r for r in caplog.records if r.name == web_guard.LOG.name and "closed the connection" in r.getMessage()]
    assert len(ours) == 5  # one line per bad message, rate-limited to 5 in the window
    assert all(r.exc_info is None and "\n" not in r.getMessage() for r in caplog.records)
    assert not [r for r in caplog.records if r.name.startswith("websockets")]  # no traceback from websockets


VISER_WORKERS = 32
"""Threads in viser's worker pool (``ViserServer``'s ``ThreadPoolExecutor(max_workers=32)``)."""


def test_estop_has_its_own_thread_while_the_worker_pool_is_saturated() -> None:
    """Pause clicks whose handling blocks take every worker of viser's pool; the E-STOP still arrives."""
    seen: queue.Queue = queue.Queue()
    release = threading.Event()

    def on_command(command: oc.OperatorCommand) -> None:
        seen.put((command, threading.current_thread().name, time.monotonic()))
        if not isinstance(command, oc.EmergencyStop):
            release.wait(30)  # a slow handler holds its worker

    async def press(app: Console) -> tuple[float, list]:
        operator, operator_id = await _operator(app)
        uuids = _panel_uuids(app, operator_id)
        for _ in range(VISER_WORKERS + 8):  # every worker busy, and more clicks waiting
            await operator.send(encode("GuiUpdateMessage", uuid=uuids["pause"], updates={"value": True}))
        wait_until(lambda: seen.qsize() >= VISER_WORKERS, what="every worker of viser's pool in a Pause")
        await operator.send(encode("GuiUpdateMessage", uuid=uuids["approve"], updates={"value": True}))
        t0 = time.monotonic()
        await operator.send(encode("GuiUpdateMessage", uuid=uuids["emergency_stop"], updates={"value": True}))
        received = taken_until(seen, lambda entry: isinstance(entry[0], oc.EmergencyStop), "the E-STOP")
        release.set()
        await operator.close()
        command, thread, at = received[-1]
        return at - t0, [command, thread, [c for c, _, _ in received[:-1]], operator_id]

    with demo_console(on_command) as app:
        latency, (command, thread, before, operator_id) = asyncio.run(press(app))
    assert isinstance(command, oc.EmergencyStop) and thread == "console-estop" and latency < 0.5
    assert before and all(isinstance(c, oc.Pause) for c in before)  # the Approve was still waiting for a worker
    assert command.client_id == operator_id and command.session in app.sessions.labels
    assert command.operator == f"console:{command.session}/tab{operator_id}"


def test_commands_carry_the_session_and_stop_when_it_ends(console) -> None:
    app, commands = console
    port = app.port

    async def run() -> tuple:
        cookie = login_cookie(port, app.token)
        operator = await connect(port, cookie=cookie)
        (operator_id,) = wait_until(lambda: app.gate.operator_ids, what="the operator tab")
        wait_until(lambda: app.operator_panel(operator_id) is not None, what="the operator panel")
        uuids = _panel_uuids(app, operator_id)
        await operator.send(encode("GuiUpdateMessage", uuid=uuids["pause"], updates={"value": True}))
        pause = commands.get(timeout=10)
        label = app.gate.session(operator_id).label
        app.guard.end_session(label)  # what the panel's "Log out" does
        await until_closed(operator)
        again = await connect(port, cookie=cookie)  # the old cookie is only a viewer's now
        wait_until(lambda: len(app.server.get_clients()) >= 1 and not app.gate.operator_ids, what="a viewer")
        await again.close()
        return pause, label, operator.close_code, operator_id

    pause, label, code, operator_id = asyncio.run(run())
    assert isinstance(pause, oc.Pause) and pause.session == label and pause.operator == f"console:{label}/tab{operator_id}"
    assert code == web_guard.CLOSE_SESSION_ENDED and label not in app.sessions.labels


def test_expired_session_disconnects_its_tabs() -> None:
    with demo_console(queue.Queue().put, session_ttl_s=1.0) as app:
        async def run() -> int | None:
            return await until_closed(await connect(app.port, cookie=login_cookie(app.port, app.token)))
        t0 = time.monotonic()
        assert asyncio.run(run()) == web_guard.CLOSE_SESSION_ENDED
        assert time.monotonic() - t0 < 5.0 and any(k == "expired" for k, _ in app.guard.events)


def test_no_growth_per_connection(console) -> None:
    app, _ = console
    port = app.port
    cookie = login_cookie(port, app.token)

    async def churn() -> None:
        for i in range(60):
            connection = await connect(port, cookie=cookie if i % 2 else None, register=False)
            await connection.close()
        for _ in range(30):
            try:
                c = await connect(port, origin="http://127.0.0.1:1", register=False)
                await c.close()
            except websockets.InvalidStatus:
                pass

    asyncio.run(churn())
    guard = app.guard
    wait_until(lambda: not any(guard.connection_tables().values()), what="guard bookkeeping released")


def test_a_viewer_may_step_through_but_any_other_message_still_costs_its_connection(console) -> None:
    """A viewer's own display controls (step slider, camera presets) have a budget of their own: 60 step
    messages in a few seconds keep it connected and reach nothing but its own view; the same viewer then
    aiming at the operator's controls is disconnected past the small budget, and nothing reached the loop."""
    app, commands = console
    port = app.port

    async def browse_then_attack() -> tuple[bool, int | None]:
        operator, operator_id = await _operator(app)
        uuids = _panel_uuids(app, operator_id)
        before = app.display_ids()
        viewer = await connect(port)
        (viewer_id,) = wait_until(lambda: app.display_ids() - before, what="the viewer's display panel")
        display = app.display_panel(viewer_id)
        assert display is not None
        step = control_id(display.step)
        try:
            for i in range(60):
                await viewer.send(encode("GuiUpdateMessage", uuid=step, updates={"value": i % 2}))
            await viewer.send(encode("GuiUpdateMessage", uuid=step, updates={"value": 2}))  # the last one
            wait_until(lambda: any(isinstance(c, oc.ShowStep) and c.target_step == 2 for c in list(commands.queue)),
                       what="the viewer's last step-through message handled")
            alive = viewer_id in app.server.get_clients()
            for uuid in uuids.values():  # now the operator's controls
                for _ in range(6):
                    with contextlib.suppress(websockets.ConnectionClosed):
                        await viewer.send(encode("GuiUpdateMessage", uuid=uuid, updates={"value": True}))
            code = await until_closed(viewer)
            await operator.send(encode("GuiUpdateMessage", uuid=uuids["pause"], updates={"value": True}))
        finally:
            await viewer.close()
            await operator.close()
        return alive, code

    while not commands.empty():
        commands.get_nowait()
    alive, code = asyncio.run(browse_then_attack())
    assert alive, "a viewer stepping through was disconnected"
    assert code == web_guard.CLOSE_VIEWER_BUDGET
    assert all(isinstance(c, oc.ShowStep) for c in _commands_until_pause(commands))
