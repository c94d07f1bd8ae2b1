"""Raw clients of the console's front door, as an attacker (or its tests and benchmark) would write them.

Plain HTTP requests and websocket clients that speak viser's wire format without a browser: log in with the
token, connect with or without the session cookie and with any ``Origin``, send hand-made GUI messages, and
:class:`Flood`: tokenless viewers that connect, idle and reconnect, plus bursts of empty login attempts.
Used by ``tests/console/test_console_access*.py`` and ``benchmarks/bench_console_access.py``.
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import multiprocessing
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Callable, Literal, TypedDict, Unpack

import msgspec
import viser
import websockets
from websockets.asyncio.client import ClientConnection

from bro_console.console import login_page
from bro_console.loop import commands as oc
from bro_console.console.estop import Press

if TYPE_CHECKING:  # imported where they are used: the probe's import stays light (the flood's child process)
    from playwright.sync_api import Page

    from bro_console.console.app import Console
    from bro_console.console.controller import ConsoleController
    from bro_console.loop.engine import DissectionLoop

SUBPROTOCOL = f"viser-v{viser.__version__}"

_FloodRequest = (tuple[Literal["ready", "stop", "outcomes"]] | tuple[Literal["idle_viewers"], int, float, bool]
                 | tuple[Literal["logins"], int])
"""What :class:`FloodProcess` asks its child: a :class:`Flood` method's name and its arguments."""
_FloodAnswer = dict[str, int] | None
"""The child's answer: counts (``outcomes``, ``logins``) or None."""


def wait_until(predicate: Callable[[], object], timeout_s: float = 60.0, what: str = "condition") -> None:
    """Poll ``predicate`` until it holds; TimeoutError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.02)
    if not predicate():
        raise TimeoutError(f"timed out waiting for {what}")


class ConsoleOptions(TypedDict, total=False):
    """The :class:`~bro_console.console.app.Console` options a probe's console may be given (the port is a
    free one, no URL is printed, the scene has no environment map)."""

    host: str
    token: str | None
    viewers: bool
    max_viewers: int
    session_ttl_s: float
    viewer_admissions: tuple[float, float]
    refusal_delay_s: float
    min_dwell_s: float


@contextlib.contextmanager
def demo_console(on_command: oc.CommandCallback, **options: Unpack[ConsoleOptions]) -> Iterator[Console]:
    """A console on any free port showing the demo step 2 of 3 (no loop); stopped at exit."""
    from bro_console.console.app import Console
    from bro_console.console.demo_view import demo_view
    from bro_console.console.scene import SceneOptions

    app = Console(on_command=on_command, port=0, print_url=False, scene_options=SceneOptions(environment_map=None),
                  **options)
    try:
        app.show(demo_view(2, latest_step=3))
        yield app
    finally:
        app.stop()


@contextlib.contextmanager
def served_loop(loop: DissectionLoop, **options: Unpack[ConsoleOptions]) -> Iterator[tuple[Console, ConsoleController]]:
    """``loop`` behind a console (controller started, ``options`` for :class:`Console`); yields (console,
    controller); stops it all at exit."""
    from bro_console.console.app import Console
    from bro_console.console.controller import ConsoleController
    from bro_console.console.scene import SceneOptions
    from bro_console.loop.runner import LoopRunner

    holder: dict[str, ConsoleController] = {}
    console = Console(on_command=lambda c: holder["c"].on_command(c), port=0, print_url=False,
                      scene_options=SceneOptions(environment_map=None), **options)
    controller = holder["c"] = ConsoleController(LoopRunner(loop), console)
    controller.start()
    try:
        yield console, controller
    finally:
        controller.close()  # e-stops the loop and joins its threads
        console.stop()
        loop.events.close()


@dataclass
class StopTiming:
    """One E-STOP press, in seconds before the loop's stop: from the browser's pointerdown on the button
    (the browser's clock is this machine's), from the press reaching the console (its async click handler on
    viser's event loop), and from Playwright's click call (which first waits for the button to be stable)."""

    from_pointerdown: float
    from_server: float
    from_click_call: float
    status_from_pointerdown: float | None = None
    """From the browser's pointerdown to the page first showing the stop, the E-STOP endpoint's confirmation
    or viser's status line (None: not seen in 30 s)."""
    first_path: str = "viser"
    """Which of the E-STOP's two paths reached the console first: "viser" or "endpoint"."""
    endpoint: EndpointStages | None = None
    """Where the E-STOP endpoint's path spent its time (None: the page sent no request the probe could see)."""


@dataclass
class EndpointStages:
    """The E-STOP endpoint's path of one press, each in seconds after the browser's pointerdown: the page's
    ``fetch`` started, the browser sent the request (None where the browser does not say), the connection
    reached the endpoint's thread, the endpoint pressed the stop."""

    fetch_started: float
    request_sent: float | None
    reached_endpoint: float | None
    pressed: float | None


def _watch_status_script() -> str:
    """Page script: ``window.statusAt`` becomes the time the page first shows the stopped status."""
    from bro_console.console.app import STOPPED_STATUS

    return f"""() => {{
    window.statusAt = null;
    const seen = () => document.body.innerText.includes({STOPPED_STATUS!r});
    new MutationObserver((_, observer) => {{
        if (window.statusAt === null && seen()) {{ window.statusAt = Date.now(); observer.disconnect(); }}
    }}).observe(document.body, {{subtree: true, childList: true, characterData: true}});
}}"""


def press_emergency_stop(page: Page, loop: DissectionLoop, console: Console,
                         before_click: Callable[[], object] | None = None) -> StopTiming:
    """Click the page's EMERGENCY STOP and time it (:class:`StopTiming`); ``before_click`` runs just before.

    The stop's time is taken when ``loop.emergency_stop()`` returns (latched, driver stopped), by a wrapper
    around it, so nothing polls the loop meanwhile."""
    received: list[float] = []
    by_path: dict[str, float] = {}
    stopped: list[float] = []
    done = threading.Event()
    line, press, emergency_stop = console._estop, console._estop.press, loop.emergency_stop

    paths: list[str] = []

    def timed_press(pressed: Press) -> None:
        received.append(time.time())
        paths.append("endpoint" if pressed.client_id is None else "viser")
        by_path.setdefault(paths[-1], received[-1])
        press(pressed)

    def timed_stop() -> None:
        emergency_stop()
        stopped.append(time.time())
        done.set()

    setattr(line, "press", timed_press)  # wrapped for the timing, restored below
    setattr(loop, "emergency_stop", timed_stop)
    try:
        button = page.get_by_role("button", name="EMERGENCY STOP")
        button.wait_for(timeout=120_000)
        page.evaluate("document.addEventListener('pointerdown', () => { window.pressedAt = Date.now(); }, "
                      "{capture: true, once: true})")
        page.evaluate(_watch_status_script())
        if before_click is not None:
            before_click()
        t0 = time.time()
        button.click()
        done.wait(30.0)
    finally:
        setattr(line, "press", press)
        setattr(loop, "emergency_stop", emergency_stop)
    if not (stopped and received and loop.emergency_stopped):
        raise TimeoutError("the loop did not stop within 30 s of the click")
    pressed_at = page.evaluate("window.pressedAt") / 1000.0
    with contextlib.suppress(Exception):  # Playwright's TimeoutError: the status never showed it
        page.wait_for_function("() => window.statusAt !== null", timeout=30_000)
    status_at = page.evaluate("window.statusAt")
    return StopTiming(stopped[0] - pressed_at, stopped[0] - received[0], stopped[0] - t0,
                      None if status_at is None else status_at / 1000.0 - pressed_at, paths[0],
                      _endpoint_stages(page, console, pressed_at, by_path.get("endpoint")))


_RESOURCE_TIMING = """() => {
    const entry = performance.getEntriesByType("resource").filter((e) => e.name.includes("/_bro/estop")).pop();
    if (entry === undefined) return null;
    const at = (t) => t > 0 ? (performance.timeOrigin + t) / 1000 : null;
    return [at(entry.startTime), at(entry.requestStart)];
}"""


def _endpoint_stages(page: Page, console: Console, pressed_at: float,
                     pressed: float | None) -> EndpointStages | None:
    """The endpoint path's stages of the press just made (the page's Resource Timing of its POST, which the
    endpoint's ``Timing-Allow-Origin`` exposes, and the endpoint's own arrival time)."""
    timing = page.evaluate(_RESOURCE_TIMING)
    if not isinstance(timing, list) or timing[0] is None:
        return None
    arrived = console.stop_endpoint.arrived_at

    def after(t: float | None) -> float | None:
        return None if t is None else float(t) - pressed_at

    return EndpointStages(float(timing[0]) - pressed_at, after(timing[1]), after(arrived), after(pressed))


def http_get(port: int, path: str, headers: dict[str, str] | None = None,
             host: str = "127.0.0.1") -> tuple[int, http.client.HTTPMessage, bytes]:
    """One GET: (status, response headers, body)."""
    connection = http.client.HTTPConnection(host, port, timeout=30)
    try:
        connection.request("GET", path, headers=headers or {})
        response = connection.getresponse()
        return response.status, response.headers, response.read()
    finally:
        connection.close()


def login_cookie(port: int, token: str) -> str:
    """Log in through the printed URL; the session cookie as ``name=value``."""
    status, headers, _ = http_get(port, f"/?token={token}")
    cookie = headers.get("Set-Cookie")
    if status != 303 or cookie is None:
        raise RuntimeError(f"login refused: {status}")
    return cookie.split(";", 1)[0]


def encode(message_type: str, **fields: object) -> bytes:
    """A client -> server message in viser's wire format (msgpack with a ``type`` key)."""
    return msgspec.msgpack.encode({"type": message_type, **fields})


CAMERA = encode("ViewerCameraMessage", wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, -0.2, 0.2), fov=1.0, near=0.01,
                far=10.0, image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))


async def connect(port: int, *, cookie: str | None = None, origin: str | None = "self",
                  subprotocol: bool = True, register: bool = True) -> ClientConnection:
    """A websocket to the console. ``origin="self"``: the console's own origin; None: no Origin header.
    ``register``: send a camera message, which makes viser treat the socket as a tab (connect callbacks run)."""
    headers = {}
    if cookie is not None:
        headers["Cookie"] = cookie
    connection = await websockets.connect(
        f"ws://127.0.0.1:{port}/", origin=(f"http://127.0.0.1:{port}" if origin == "self" else origin),  # type: ignore[arg-type]
        subprotocols=[SUBPROTOCOL] if subprotocol else None,  # type: ignore[list-item]
        additional_headers=headers, max_size=None, open_timeout=30, ping_interval=None)
    if register:
        await connection.send(CAMERA)
    return connection


async def until_closed(connection: ClientConnection) -> int | None:
    """Read (and drop) everything until the server closes ``connection``; its close code."""
    try:
        async for _ in connection:
            pass
    except websockets.ConnectionClosed:
        pass
    return connection.close_code


async def _empty_login(port: int) -> int:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write((f"GET {login_page.SESSION_PATH} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
                  f"{login_page.TOKEN_HEADER}: \r\n\r\n").encode())
    await writer.drain()
    line = await reader.readline()
    writer.close()
    return int(line.split()[1]) if line else 0


class Flood:
    """Tokenless load on a console, on an event loop of its own (a background thread).

    :meth:`idle_viewers` keeps ``n`` tokenless websocket clients (the console's own Origin, viser's
    subprotocol: the most a page can do) connecting, idling and reconnecting every ``every_s``;
    :meth:`logins` fires ``n`` empty login attempts at once. ``outcomes`` counts what came back.
    """

    def __init__(self, port: int) -> None:
        self.port = port
        self.outcomes: Counter[str] = Counter()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="flood", daemon=True)
        self._thread.start()

    def idle_viewers(self, n: int, every_s: float = 10.0, register: bool = False) -> None:
        """``n`` tokenless clients that connect, stay ``every_s`` and reconnect. ``register``: each sends a
        camera message (so viser builds it a tab and streams it the scene, which it reads as a browser
        would) and retries at once when refused, as an aggressive page would."""
        for _ in range(n):
            asyncio.run_coroutine_threadsafe(self._viewer(every_s, register), self._loop)

    def logins(self, n: int, timeout_s: float = 60.0) -> Counter[str]:
        """``n`` empty login attempts at once; waits for their answers (status -> count)."""
        async def burst() -> list[int | BaseException]:
            return list(await asyncio.gather(*(_empty_login(self.port) for _ in range(n)), return_exceptions=True))
        statuses = asyncio.run_coroutine_threadsafe(burst(), self._loop).result(timeout_s)
        counts = Counter("login error" if isinstance(s, BaseException) else f"login {s}" for s in statuses)
        self.outcomes.update(counts)
        return counts

    def logins_now(self, n: int) -> threading.Thread:
        """Start :meth:`logins` on a thread and return it once the attempts are on their way (5 ms)."""
        thread = threading.Thread(target=self.logins, args=(n,), name="flood-logins", daemon=True)
        thread.start()
        time.sleep(0.005)
        return thread

    async def _viewer(self, every_s: float, register: bool) -> None:
        retry_s = 0.05 if register else every_s
        while True:
            try:
                connection = await connect(self.port, register=register)
            except websockets.InvalidStatus as refused:
                self.outcomes[f"viewer refused {refused.response.status_code}"] += 1
                await asyncio.sleep(retry_s)
                continue
            except (OSError, asyncio.TimeoutError):
                self.outcomes["viewer error"] += 1
                await asyncio.sleep(retry_s)
                continue
            self.outcomes["tab registered" if register else "viewer accepted"] += 1
            drain = asyncio.ensure_future(until_closed(connection))
            try:
                await asyncio.sleep(every_s)
            finally:
                await connection.close()
                await drain

    def stop(self) -> None:
        """Close every client and end the flood's event loop."""
        async def shutdown() -> None:
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        asyncio.run_coroutine_threadsafe(shutdown(), self._loop).result(30)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10)
        self._loop.close()


class FloodProcess:
    """A :class:`Flood` in a child process, as an attacker would run it: it competes with the console for the
    CPU, not for the console's interpreter lock. Same methods as :class:`Flood`."""

    def __init__(self, port: int) -> None:
        context = multiprocessing.get_context("spawn")
        self._pipe, child = context.Pipe()
        self._lock = threading.Lock()
        self._process = context.Process(target=_flood_main, args=(port, child), name="flood", daemon=True)
        self._process.start()
        self._ask(("ready",))

    def _ask(self, request: _FloodRequest, *, timeout_s: float = 120.0) -> _FloodAnswer:
        """Send ``request`` (a method's name and arguments) to the flood process; its answer (counts or None)."""
        with self._lock:
            self._pipe.send(request)
            if not self._pipe.poll(timeout_s):
                raise TimeoutError(f"the flood process did not answer {request[0]!r} (exit code {self._process.exitcode})")
            return self._pipe.recv()

    def idle_viewers(self, n: int, every_s: float = 10.0, register: bool = False) -> None:
        self._ask(("idle_viewers", n, every_s, register))

    @property
    def outcomes(self) -> Counter[str]:
        return Counter(self._ask(("outcomes",)) or {})

    def logins(self, n: int) -> Counter[str]:
        return Counter(self._ask(("logins", n)) or {})

    def logins_now(self, n: int) -> threading.Thread:
        """Start :meth:`logins` on a thread and return it once the attempts are on their way (5 ms)."""
        thread = threading.Thread(target=self.logins, args=(n,), name="flood-logins", daemon=True)
        thread.start()
        time.sleep(0.005)
        return thread

    def stop(self) -> None:
        self._ask(("stop",))
        self._process.join(timeout=30)


def _flood_main(port: int, pipe: Connection[_FloodAnswer, _FloodRequest]) -> None:
    flood = Flood(port)
    while True:
        request = pipe.recv()
        if request[0] == "stop":
            flood.stop()
            pipe.send(None)
            return
        if request[0] == "ready":
            pipe.send(None)
        elif request[0] == "idle_viewers":
            flood.idle_viewers(*request[1:])
            pipe.send(None)
        elif request[0] == "logins":
            pipe.send(dict(flood.logins(*request[1:])))
        elif request[0] == "outcomes":
            pipe.send(dict(flood.outcomes))
