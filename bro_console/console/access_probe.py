"""Raw clients of the console's front door, as an attacker (or its tests and benchmark) would write them.

Plain HTTP requests and websocket clients that speak viser's wire format without a browser: log in with the
token, connect with or without the session cookie and with any ``Origin``, send hand-made GUI messages, and
:class:`Flood`: tokenless viewers that connect, idle and reconnect, plus bursts of empty login attempts.
Used by ``tests/console/test_console_access*.py`` and ``benchmarks/bench_console_access.py``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import http.client
import threading
from collections import Counter
from typing import Any

import msgspec
import viser
import websockets
from websockets.asyncio.client import ClientConnection

from bro_console.console import login_page

SUBPROTOCOL = f"viser-v{viser.__version__}"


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


def encode(message_type: str, **fields: Any) -> bytes:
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


async def _drain(connection: ClientConnection) -> None:
    try:
        async for _ in connection:
            pass
    except websockets.ConnectionClosed:
        pass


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
        self._tasks: list[concurrent.futures.Future[None]] = []

    def idle_viewers(self, n: int, every_s: float = 10.0) -> None:
        for _ in range(n):
            self._tasks.append(asyncio.run_coroutine_threadsafe(self._viewer(every_s), self._loop))

    def logins(self, n: int, timeout_s: float = 60.0) -> Counter[str]:
        """``n`` empty login attempts at once; waits for their answers (status -> count)."""
        async def burst() -> list[int]:
            return list(await asyncio.gather(*(_empty_login(self.port) for _ in range(n)), return_exceptions=False))
        statuses = asyncio.run_coroutine_threadsafe(burst(), self._loop).result(timeout_s)
        counts = Counter(f"login {s}" for s in statuses)
        self.outcomes.update(counts)
        return counts

    async def _viewer(self, every_s: float) -> None:
        while True:
            try:
                connection = await connect(self.port, register=False)
            except websockets.InvalidStatus as refused:
                self.outcomes[f"viewer refused {refused.response.status_code}"] += 1
                await asyncio.sleep(every_s)
                continue
            except (OSError, asyncio.TimeoutError):
                self.outcomes["viewer error"] += 1
                await asyncio.sleep(every_s)
                continue
            self.outcomes["viewer accepted"] += 1
            drain = asyncio.ensure_future(_drain(connection))
            await asyncio.sleep(every_s)
            await connection.close()
            await drain

    def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10)
