"""The EMERGENCY STOP's second path into the console: a small HTTP endpoint on a thread of its own.

viser carries the E-STOP click, like every other message, on its one asyncio event loop, which also
answers every HTTP request and websocket handshake of every client. A flood of tokenless clients (tabs that
register and reconnect, hundreds of login attempts) keeps that loop busy, and a click queued behind it waited
up to half a second (issue 24). So the operator's page sends each E-STOP press twice: through viser as
before, and as ``POST /_bro/estop`` to this endpoint, which viser's loop never touches. Whichever arrives first
stops the robot (stopping is idempotent: :class:`~bro_console.console.estop.EmergencyStopLine` handles presses
waiting together once).

The endpoint listens on the console's interface, on a port of its own (the page learns it from a ``<meta>``
tag and may connect to it by the page's Content-Security-Policy). Each request is checked as the front door
checks a websocket handshake (:class:`~bro_console.console.web_guard.WebGuard`), and anything else is refused
with nothing pressed:

- exactly one ``Host``, one the console accepts (localhost, the bind name or an IP literal: no DNS rebinding);
- exactly one ``Origin``, the console page's own (``http://<accepted host>:<console port>``): a page of another
  site or of another port of this host cannot press it, although cookies are not isolated by port;
- the operator's session cookie, live (a viewer's page, a logged-out or expired session: 403);
- ``POST`` to exactly ``/_bro/estop``, a body of at most 64 bytes.

The answer (204) comes once the loop has latched the stop and the driver was told to stop, so the page's
"confirmed" notice (:mod:`~bro_console.console.shortcuts`) never claims a stop that did not happen. At most
:data:`MAX_CONCURRENT` requests are served at once, each with a :data:`REQUEST_TIMEOUT_S` socket deadline;
connections beyond that are closed at once, so a flood costs threads nothing and viser's path still works.
"""

from __future__ import annotations

import http
import socket
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

from bro_console.console.access import LINES, Session

if TYPE_CHECKING:
    from bro_console.console.web_guard import WebGuard

STOP_PATH = "/_bro/estop"
MAX_BODY_BYTES = 64
MAX_CONCURRENT = 16
REQUEST_TIMEOUT_S = 2.0
CONFIRM_TIMEOUT_S = 5.0
"""How long a request waits for the stop to be latched before it answers 503 ("not confirmed")."""

_Peer = tuple[str, int] | tuple[str, int, int, int]
"""A TCP client's address: (host, port) over IPv4, (host, port, flowinfo, scope_id) over IPv6."""

PressFn = Callable[[Session, threading.Event], None]
"""Press the E-STOP for ``session``; set the event once the loop has latched the stop."""


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False

    def __init__(self, address: tuple[str, int], endpoint: StopEndpoint, family: socket.AddressFamily) -> None:
        self.address_family = family
        self.endpoint = endpoint
        self._slots = threading.BoundedSemaphore(MAX_CONCURRENT)
        super().__init__(address, _Handler)

    def process_request(self, request: socket.socket | tuple[bytes, socket.socket], client_address: _Peer) -> None:
        self.endpoint.arrived_at = time.time()
        if not self._slots.acquire(blocking=False):  # a flood: closed at once, no thread spent on it
            self.endpoint.refused("busy", str(client_address[0]))
            self.shutdown_request(request)
            return
        super().process_request(request, client_address)

    def process_request_thread(self, request: socket.socket | tuple[bytes, socket.socket],
                               client_address: _Peer) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    timeout = REQUEST_TIMEOUT_S
    protocol_version = "HTTP/1.1"
    server_version = "bro-console"
    sys_version = ""

    def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
        self.server.endpoint.answer(self)

    def _not_allowed(self) -> None:
        self.server.endpoint.reply(self, http.HTTPStatus.METHOD_NOT_ALLOWED, refused=("method", self.command))

    do_GET = do_HEAD = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _not_allowed  # noqa: N815

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002 (http.server's signature)
        pass  # refusals are logged by the endpoint, rate-limited

    def log_error(self, format: str, *args: object) -> None:  # noqa: A002
        self.server.endpoint.refused("bad-request", ascii(format % args)[:100])


class StopEndpoint:
    """``POST /_bro/estop`` on its own port and threads (see the module docstring).

    Args:
        guard: the console's front door (accepted hosts, the session cookie).
        host: the interface the console binds; the endpoint binds the same one, on a free port.
        console_port: the port of the console's page (the only origin allowed to press).
        press: presses the E-STOP for an operator session (see :data:`PressFn`).
    """

    def __init__(self, guard: WebGuard, *, host: str, console_port: int, press: PressFn) -> None:
        self._guard = guard
        self._console_port = console_port
        self._press = press
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._server = _Server((host, 0), self, family)
        self.port: int = self._server.server_address[1]
        self.presses = 0
        """Presses accepted so far (each answered 204 or 503)."""
        self.arrived_at: float | None = None
        """When the latest connection reached the endpoint's thread (epoch seconds; for latency measurements)."""
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="console-estop-http", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and close the port."""
        self._server.shutdown()
        self._server.server_close()

    def answer(self, handler: _Handler) -> None:
        """Check one POST (see the module docstring) and press, or refuse with nothing pressed."""
        hosts = handler.headers.get_all("Host") or []
        if len(hosts) != 1 or not self._guard.host_allowed(hosts[0]):
            return self.reply(handler, http.HTTPStatus.FORBIDDEN, refused=("host", ascii(hosts[:2])[:80]))
        origins = handler.headers.get_all("Origin") or []
        origin = origins[0] if len(origins) == 1 else None
        if origin is None or not self._origin_allowed(origin):
            return self.reply(handler, http.HTTPStatus.FORBIDDEN, refused=("origin", ascii(origins[:2])[:80]))
        if handler.path != STOP_PATH:
            return self.reply(handler, http.HTTPStatus.NOT_FOUND, refused=("path", ascii(handler.path[:60])))
        length = handler.headers.get("Content-Length", "0")
        if not length.isdigit() or int(length) > MAX_BODY_BYTES:
            return self.reply(handler, http.HTTPStatus.REQUEST_ENTITY_TOO_LARGE, refused=("body", ascii(length[:20])))
        handler.rfile.read(int(length))
        session = self._guard.session_from_cookies(handler.headers.get_all("Cookie") or [])
        if session is None:
            return self.reply(handler, http.HTTPStatus.FORBIDDEN, refused=("session", str(handler.client_address[0])),
                              origin=origin)
        latched = threading.Event()
        self._press(session, latched)
        self.presses += 1
        confirmed = latched.wait(CONFIRM_TIMEOUT_S)
        self.reply(handler, http.HTTPStatus.NO_CONTENT if confirmed else http.HTTPStatus.SERVICE_UNAVAILABLE,
                   origin=origin)

    def _origin_allowed(self, origin: str) -> bool:
        try:
            parts = urlsplit(origin)
            port = parts.port
        except ValueError:
            return False
        return (parts.scheme == "http" and port == self._console_port and not parts.path and not parts.query
                and self._guard.host_allowed(parts.netloc))

    def reply(self, handler: _Handler, status: http.HTTPStatus, *, refused: tuple[str, str] | None = None,
              origin: str | None = None) -> None:
        """Answer with ``status`` and no body; a refusal is logged (rate-limited) and kept in the guard's events.
        ``origin``: the checked page origin, allowed to read the answer (CORS)."""
        if refused is not None:
            self.refused(*refused)
        handler.send_response(status.value)
        handler.send_header("Content-Length", "0")
        handler.send_header("Cache-Control", "no-store")
        handler.send_header("X-Content-Type-Options", "nosniff")
        if origin is not None:
            handler.send_header("Access-Control-Allow-Origin", origin)
            handler.send_header("Access-Control-Allow-Credentials", "true")
            handler.send_header("Vary", "Origin")
            handler.send_header("Timing-Allow-Origin", origin)  # the page may time its own press
        if status != http.HTTPStatus.NO_CONTENT:
            handler.send_header("Connection", "close")
            handler.close_connection = True
        handler.end_headers()

    def refused(self, kind: str, detail: str) -> None:
        """Record a refused request (one rate-limited log line)."""
        self._guard.events.append((f"estop-{kind}", detail))
        LINES.warning("E-STOP endpoint refused (%s): %s", kind, detail)
