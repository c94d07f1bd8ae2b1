"""The console's front door, inside viser's own server: every HTTP request and websocket handshake passes here.

viser 1.1.1 serves its page and its websocket on one port with ``websockets.asyncio.server.serve(...,
process_request=<viser's static file server>)`` and has no authentication hook. websockets' ``process_request``
*is* the supported hook for exactly this (it runs on the event loop for every request, before the
handshake, and may answer it), so :meth:`WebGuard.start` builds the :class:`viser.ViserServer` with
viser's own ``process_request`` wrapped by :meth:`WebGuard._handle`. Nothing of viser is copied and no
proxy stands in front, so there is no second port: the only way in is this function. The wrapping happens
while viser's server thread calls ``serve`` (identified by that thread, under a lock); if it did not
happen, :meth:`start` refuses to serve.

What it enforces (nothing here waits on a browser or uses a worker thread):

- **Host**: ``localhost``, the bind name or an IP literal, so a DNS-rebinding page cannot be same-origin.
- **Websocket handshakes**: ``Origin`` must be the console's own (``http://`` + Host); viser's subprotocol
  must be offered; the session cookie makes the tab an operator's, otherwise it is a viewer, admitted only
  while fewer than ``max_viewers`` viewers are connected, at a bounded rate (``viewer_admissions``: each
  admission replays the whole scene on the event loop that carries the E-STOP), and never with
  ``viewers=False``.
- **Login**: ``/?token=`` (the printed URL) and ``/_bro/session`` (the login page's request, token in a
  header) are rate-limited together (a token bucket); a good token sets an HttpOnly, SameSite=Strict
  cookie and the URL form redirects to ``/``, so the token leaves the address bar.
- **The page**: served with a Content-Security-Policy (``connect-src`` the console's own origin and its
  E-STOP endpoint, :mod:`~bro_console.console.stop_endpoint`, whose port the page carries in a ``<meta>``;
  ``frame-ancestors 'none'``; scripts only viser's own bootstrap and the console's page script by hash); a page load into a frame is
  refused; ``?websocket=`` and ``?playbackPath=`` are redirected away before viser's page can read them.
  Which page a request is for is decided by :func:`served_file`, viser's own rule, for every decision: every
  spelling of the page path (``//``, ``/./``, ``/%69ndex.html``, ...) gets the redirect, the frame check and
  the CSP.
- **Viewers' messages**: a viewer has no robot control, so any GUI or click message from it counts against
  a small budget; past it the connection is closed. The display controls a viewer is given (step-through,
  camera presets: :meth:`WebGuard.allow_viewer_controls`) count against a larger budget of their own, so
  dragging the step slider is not an attack; a message for any other element still counts against the
  small one. viser's share-URL handlers are removed.
- **Bad messages**: websockets logs a failing connection handler with a full traceback; for guarded
  connections that becomes one rate-limited line.

viser internals read here (written against viser 1.1.1; :meth:`WebGuard.start` checks them and refuses to
serve unguarded, and tests/console/test_console_access*.py exercise each): ``_websock_server``
(``_server_thread``, ``_live_connections``, ``_background_event_loop``, ``register_handler`` /
``unregister_handler``).
"""

from __future__ import annotations

import asyncio
import base64
import functools
import gzip
import hashlib
import http
import ipaddress
import logging
import re
import secrets
import threading
import time
import weakref
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Awaitable, Callable, Iterable, ParamSpec, TypeVar, cast
from urllib.parse import parse_qsl, unquote, urlencode

import viser
import websockets.asyncio.server as ws_server
from viser import _messages
from websockets.asyncio.server import ServerConnection
from websockets.datastructures import Headers
from websockets.http11 import Request, Response
from websockets.protocol import State

from bro_console.console import login_page, shortcuts
from bro_console.console.access import LINES, LOG, RateLimitedLog, Session, SessionRegistry, TokenBucket


PAGE_FILE = "index.html"
"""The file viser serves as its page (for ``/`` and every other spelling of it, see :func:`served_file`)."""
UNFOLLOWED_PARAMS = ("websocket", "playbackPath")  # viser's page would connect to / load from these
# Messages a tab sends only when it acts on something; a viewer has nothing to act on.
ACTION_MESSAGES: tuple[type[_messages.Message], ...] = (
    _messages.GuiUpdateMessage, _messages.GuiButtonHoldMessage, _messages.GuiFormSubmitMessage,
    _messages.GuiFormDirtyMessage, _messages.FileTransferStartUpload, _messages.FileTransferPart,
    _messages.CommandTriggerMessage, _messages.SceneNodeClickMessage, _messages.ScenePointerMessage,
    _messages.ShareUrlRequest, _messages.ShareUrlDisconnect)
CAMERA_MESSAGES: tuple[type[_messages.Message], ...] = (_messages.ViewerCameraMessage,)
OTHER_MESSAGES: tuple[type[_messages.Message], ...] = tuple(sorted(
    (c for c in vars(_messages).values() if isinstance(c, type) and issubclass(c, _messages.Message)
     and c is not _messages.Message and c not in ACTION_MESSAGES + CAMERA_MESSAGES), key=lambda c: c.__name__))
"""Every other message type viser knows: a viewer's count against a budget of their own too."""
CLOSE_SESSION_ENDED = 4001
CLOSE_VIEWER_BUDGET = 4002

_START_LOCK = threading.Lock()
_GUARDED: "weakref.WeakSet[ServerConnection]" = weakref.WeakSet()




class _OneLineHandlerErrors(logging.Filter):
    """websockets logs a connection whose handler raised (viser's, on a malformed message) with a full
    traceback; for connections that came through a guard, log one rate-limited line instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        connection = getattr(record, "websocket", None)
        if connection is None or connection not in _GUARDED or record.levelno < logging.ERROR:
            return True  # not a guarded connection's failure ("connection open" and the like pass as they are)
        error = record.exc_info[1] if record.exc_info else None
        reason = f"{type(error).__name__}: {str(error)[:100]}" if error is not None else record.getMessage()[:100]
        LINES.warning("closed the connection of %s: %s", _peer(connection), ascii(reason))
        return False


_FILTER = _OneLineHandlerErrors()
logging.getLogger("websockets.server").addFilter(_FILTER)


def served_file(target: str) -> str | None:
    """The file (relative to viser's build folder) that viser 1.1.1 serves for the request target ``target``,
    by viser's own rule, or None when viser answers 404 for a ``..`` segment.

    viser cuts the query at the first ``?``, percent-decodes, turns ``\\`` into ``/``, drops empty and
    ``.`` segments and serves ``index.html`` for none: so ``/``, ``//``, ``/./``, ``/%69ndex.html`` and
    ``/index.html/`` are all its page. Every decision of the guard about a path is made on this name, so
    the guard and viser never disagree about which page a request gets.
    """
    path = unquote(target.partition("?")[0]).replace("\\", "/")
    segments = [segment for segment in path.split("/") if segment and segment != "."]
    if ".." in segments:
        return None
    return "/".join(segments) or PAGE_FILE


def request_query(target: str) -> list[tuple[str, str]]:
    """The query of request target ``target`` as viser's page reads it (``URLSearchParams`` of
    ``location.search``: after the first ``?``, split on ``&``, ``+`` and percent escapes decoded)."""
    return parse_qsl(target.partition("?")[2].partition("#")[0], keep_blank_values=True)


def _peer(connection: ServerConnection) -> str:
    try:
        address = connection.remote_address
        return f"{address[0]}:{address[1]}"
    except Exception:
        return "a client"


@functools.lru_cache(maxsize=1)
def _viser_script_hashes() -> tuple[str, ...]:
    """CSP hash sources of the inline scripts of viser's page (its bootstrap, which loads the app)."""
    page = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_text(encoding="utf-8")
    scripts = re.findall(r"<script\b[^>]*>(.*?)</script>", page, flags=re.S)
    if not scripts:
        raise RuntimeError("viser's page has no inline script to allow: its build changed; refusing to serve")
    return tuple(f"'sha256-{base64.b64encode(hashlib.sha256(s.encode()).digest()).decode()}'" for s in scripts)


def page_policy(host: str, stop_port: int | None = None) -> str:
    """The Content-Security-Policy of viser's page, as served to ``host`` (the request's Host header);
    ``stop_port``: the E-STOP endpoint's port on the same host (:mod:`~bro_console.console.stop_endpoint`),
    the one other place the page may send to.

    Scripts: viser's bootstrap and the console's keyboard shortcuts (:mod:`~bro_console.console.shortcuts`)
    by hash, and what the bootstrap loads (``'strict-dynamic'``); no inline event handlers,
    so HTML rendered by viser cannot run script. Network: only this origin (``data:``/``blob:`` are
    in-page resources viser fetches, e.g. its WebAssembly decoders).
    """
    return "; ".join((
        "default-src 'none'",
        f"script-src {' '.join(_viser_script_hashes())} {shortcuts.SCRIPT_HASH} 'strict-dynamic' 'wasm-unsafe-eval'",
        "worker-src 'self' blob: data:",
        "style-src 'self' 'unsafe-inline'",
        "img-src 'self' data: blob:",
        "font-src 'self' data:",
        "media-src 'self' data: blob:",
        f"connect-src 'self' ws://{host}{_stop_origin(host, stop_port)} data: blob:",
        "frame-ancestors 'none'",
        "base-uri 'none'",
        "form-action 'none'",
        "object-src 'none'",
    ))


def _stop_origin(host: str, stop_port: int | None) -> str:
    """`` http://<host's name>:<stop_port>`` for the page's ``connect-src`` (empty without an endpoint)."""
    if stop_port is None:
        return ""
    name = host[: host.index("]") + 1] if host.startswith("[") else host.rpartition(":")[0] or host
    return f" http://{name}:{stop_port}"


LOGIN_POLICY = ("default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self'; "
                "frame-ancestors 'none'; base-uri 'none'; form-action 'none'")


_P = ParamSpec("_P")
_R = TypeVar("_R")
_ProcessRequest = Callable[[ServerConnection, Request], Response | None]
"""A websockets ``process_request`` hook (viser's)."""
_GuardedProcessRequest = Callable[[ServerConnection, Request], Response | None | Awaitable[Response]]
"""The guard's hook in front of it (it may answer later: a refusal's delay)."""


def _with_process_request(real: Callable[_P, _R], when: Callable[[], bool],
                          install: Callable[[_ProcessRequest | None], _GuardedProcessRequest]) -> Callable[_P, _R]:
    """``real`` (websockets' ``serve``) whose ``process_request`` keyword is replaced by ``install(it)`` on the
    calls made while ``when()`` holds."""
    def serve(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        if when():
            original = cast("_ProcessRequest | None", kwargs.get("process_request"))  # viser's: synchronous
            kwargs["process_request"] = install(original)
        return real(*args, **kwargs)
    return serve


def control_id(handle: viser.GuiInputHandle | viser.GuiButtonHandle) -> str:
    """The id viser's wire messages address GUI control ``handle`` by (a ``GuiUpdateMessage``'s ``uuid``)."""
    return str(handle._impl.uuid)


class WebGuard:
    """The access layer in front of viser's page and websocket (see the module docstring).

    Args:
        sessions: the operator token and sessions.
        viewers: admit tabs without a session as read-only viewers (``serve --no-viewers``: False).
        max_viewers: viewers connected at once; further viewer handshakes are refused (503).
        bind_host: the interface the console binds (its name is an accepted Host).
        login_rate: (burst, per second) of token-bearing requests, all sources together.
        viewer_budget: (messages, seconds): action messages a viewer may send before it is disconnected.
        viewer_display_budget: (messages, seconds): the same for messages to the viewer's own display
            controls (see :meth:`allow_viewer_controls`).
        viewer_camera_budget: (messages, seconds): camera messages (a browser sends one per frame while its
            view is dragged, at most about 60 a second).
        viewer_other_budget: (messages, seconds): every other message type.
        viewer_admissions: (burst, per second) of viewer handshakes admitted, all sources together. Each
            admitted viewer costs a replay of the whole scene, serialised on viser's event loop, which
            also carries the operator's E-STOP click: tabs that connect, register and reconnect must not
            be able to keep that loop busy, so past this rate a viewer handshake is refused (503).
        refusal_delay_s: a refused viewer handshake (503) is answered after this delay (see
            :meth:`_after_delay`).
    """

    def __init__(self, sessions: SessionRegistry, *, viewers: bool = True, max_viewers: int = 8,
                 bind_host: str = "127.0.0.1", login_rate: tuple[float, float] = (10.0, 1.0),
                 viewer_budget: tuple[int, float] = (20, 10.0),
                 viewer_display_budget: tuple[int, float] = (150, 10.0),
                 viewer_camera_budget: tuple[int, float] = (1200, 10.0),
                 viewer_other_budget: tuple[int, float] = (100, 10.0),
                 viewer_admissions: tuple[float, float] = (8.0, 0.5), refusal_delay_s: float = 1.0) -> None:
        self.sessions = sessions
        self.viewers = viewers
        self.max_viewers = max_viewers
        self.cookie_name = f"bro_console_{secrets.token_hex(4)}"  # per instance: two consoles on one host
        self._names = {"localhost", bind_host.lower()}
        self._logins = TokenBucket(*login_rate)
        self._viewer_admissions = TokenBucket(*viewer_admissions)
        self.refusal_delay_s = refusal_delay_s
        self._budgets = {"action": viewer_budget, "display": viewer_display_budget, "camera": viewer_camera_budget,
                         "other": viewer_other_budget}
        self._display_controls: dict[int, frozenset[str]] = {}  # client id -> GUI uuids it may use
        self._lock = threading.Lock()
        self._session_of: "weakref.WeakKeyDictionary[ServerConnection, Session]" = weakref.WeakKeyDictionary()
        self._viewer_connections: set[ServerConnection] = set()
        self._open: set[ServerConnection] = set()  # admitted, not yet closed (each has a release task)
        self._spent: dict[str, dict[ServerConnection, deque[float]]] = {kind: {} for kind in self._budgets}
        self._tasks: set[asyncio.Task[None]] = set()
        self._server: viser.ViserServer | None = None
        self._installed = False
        self._stop = threading.Event()
        self.events: deque[tuple[str, str]] = deque(maxlen=500)  # (kind, detail): what was refused, for tests
        self.stop_port: int | None = None
        """The E-STOP endpoint's port (:mod:`~bro_console.console.stop_endpoint`), told to the page."""

    # ------------------------------------------------------------------ starting viser behind the guard
    def start(self, *, host: str, port: int, label: str) -> viser.ViserServer:
        """Start a :class:`viser.ViserServer` whose every request passes through this guard."""
        server = viser.ViserServer.__new__(viser.ViserServer)
        real_serve = ws_server.serve
        guard = self

        def viser_serving() -> bool:
            infra = server.__dict__.get("_websock_server")
            return infra is not None and infra.__dict__.get("_server_thread") is threading.current_thread()

        def install(original: _ProcessRequest | None) -> _GuardedProcessRequest:
            wrapped = guard._wrap(original)
            guard._installed = True
            return wrapped

        serve = _with_process_request(real_serve, viser_serving, install)

        with _START_LOCK:
            setattr(ws_server, "serve", serve)
            try:
                viser.ViserServer.__init__(server, host=host, port=port, label=label, verbose=False)
            finally:
                setattr(ws_server, "serve", real_serve)
        infra = server._websock_server
        if not (self._installed and isinstance(getattr(infra, "_live_connections", None), dict)
                and getattr(infra, "_background_event_loop", None) is not None):
            server.stop()
            raise RuntimeError("could not put the access layer in front of viser's server (viser changed?); "
                               "refusing to serve the console unguarded")
        self._server = server
        infra.unregister_handler(_messages.ShareUrlRequest)
        infra.unregister_handler(_messages.ShareUrlDisconnect)
        for message_class in ACTION_MESSAGES:
            infra.register_handler(message_class, self._count_action)
        for message_class in CAMERA_MESSAGES:
            infra.register_handler(message_class, functools.partial(self._count, "camera"))
        for message_class in OTHER_MESSAGES:
            infra.register_handler(message_class, functools.partial(self._count, "other"))
        threading.Thread(target=self._expire_sessions, name="console-sessions", daemon=True).start()
        return server

    def stop(self) -> None:
        """Stop the session-expiry thread (the caller stops the viser server)."""
        self._stop.set()

    def limit_logins(self, bucket: TokenBucket) -> None:
        """Limit token-bearing requests (all sources together) by ``bucket`` from now on."""
        self._logins = bucket

    def _wrap(self, original: _ProcessRequest | None) -> _GuardedProcessRequest:
        def process_request(connection: ServerConnection, request: Request) -> Response | None | Awaitable[Response]:
            try:
                response = self._handle(connection, request, original)
            except Exception as error:  # never a traceback per request
                LINES.warning("request %s failed: %s", ascii(request.path[:80]), type(error).__name__)
                return _response(http.HTTPStatus.INTERNAL_SERVER_ERROR, "internal error\n")
            if response is not None and response.status_code == http.HTTPStatus.SERVICE_UNAVAILABLE:
                return self._after_delay(connection, response)  # a refused viewer waits: its retries cost less
            return response
        return process_request

    async def _after_delay(self, connection: ServerConnection, response: Response) -> Response:
        """``response`` after :attr:`refusal_delay_s`: a page that retries as soon as it is refused (a viewer
        over the cap or the admission rate) then retries once per delay, not as fast as the event loop
        can refuse it (each handshake is parsed on the loop that reads the operator's E-STOP).

        A client that leaves during the delay gets no answer: websockets would write the refusal to a closed
        connection and log that as an internal error with its traceback, once per such client (a flood that
        gives up and reconnects). Its handshake is abandoned instead, as a cancelled one is (quietly, the
        transport aborted by websockets)."""
        gone = connection.connection_lost_waiter
        await asyncio.wait([gone], timeout=self.refusal_delay_s)
        if gone.done() or connection.protocol.state is State.CLOSED:
            raise asyncio.CancelledError  # the only exception websockets' handshake lets pass without logging
        return response

    # ------------------------------------------------------------------ sessions and tabs
    def session_of(self, client_id: int) -> Session | None:
        """The live session the handshake of viser client ``client_id`` carried (None: a viewer)."""
        connection = self._connection(client_id)
        with self._lock:
            session = None if connection is None else self._session_of.get(connection)
        if session is None or not self.sessions.is_live(session.label):
            return None
        return session

    def end_session(self, label: str) -> None:
        """Log the session ``label`` out: forget it and disconnect its tabs (they come back as viewers)."""
        self.sessions.end(label)
        self.events.append(("logout", label))
        self._close_session_tabs(label)

    def close_client(self, client_id: int, code: int, reason: str) -> None:
        """Close viser client ``client_id``'s websocket (callable from any thread)."""
        connection = self._connection(client_id)
        if connection is not None:
            self._close(connection, code, reason)

    def _connection(self, client_id: int) -> ServerConnection | None:
        if self._server is None:
            return None
        connection: ServerConnection | None = self._server._websock_server._live_connections.get(client_id)
        return connection

    def _close(self, connection: ServerConnection, code: int, reason: str) -> None:
        assert self._server is not None
        loop = self._server._websock_server._background_event_loop
        if loop is not None and not loop.is_closed():
            asyncio.run_coroutine_threadsafe(connection.close(code, reason), loop)

    def _close_session_tabs(self, label: str) -> None:
        with self._lock:
            tabs = [c for c, s in self._session_of.items() if s.label == label]
        for connection in tabs:
            self._close(connection, CLOSE_SESSION_ENDED, "operator session ended")

    def _expire_sessions(self) -> None:
        interval = min(5.0, self.sessions.ttl_s / 4)
        while not self._stop.wait(interval):
            for label in self.sessions.expire():
                self.events.append(("expired", label))
                LOG.warning("operator session %s expired; its tabs are viewers now", label)
                self._close_session_tabs(label)

    def allow_viewer_controls(self, client_id: int, uuids: Iterable[str]) -> None:
        """Viewer tab ``client_id``'s own display controls (GUI element uuids): updates of these count against
        the display budget, not the small one (they change only that tab's view). No uuids: forget the tab."""
        with self._lock:
            allowed = frozenset(uuids)
            if allowed:
                self._display_controls[client_id] = allowed
            else:
                self._display_controls.pop(client_id, None)

    def connection_tables(self) -> dict[str, int]:
        """How many entries each of the guard's per-connection tables holds (for leak tests: all 0 once every
        connection has closed)."""
        with self._lock:
            tables = {"display_controls": len(self._display_controls), "viewer_connections": len(self._viewer_connections),
                      "open_connections": len(self._open), "sessions_of": len(self._session_of),
                      "release_tasks": len(self._tasks)}
            tables.update({f"spent_{kind}": len(ledger) for kind, ledger in self._spent.items()})
        tables["viser_live_connections"] = 0 if self._server is None else len(self._server._websock_server._live_connections)
        return tables

    def _count_action(self, client_id: int, message: _messages.Message) -> None:
        """On the event loop, for every action message: a viewer's count against its budget (the display
        budget for an update of one of its own display controls)."""
        with self._lock:
            display = (isinstance(message, _messages.GuiUpdateMessage)
                       and message.uuid in self._display_controls.get(client_id, frozenset()))
        self._count("display" if display else "action", client_id, message)

    def _count(self, kind: str, client_id: int, _message: _messages.Message) -> None:
        """On the event loop: one message of budget ``kind`` from ``client_id``; a viewer past the budget
        (messages in a sliding window) is disconnected."""
        connection = self._connection(client_id)
        if connection is None or self.session_of(client_id) is not None:
            return
        limit, window = self._budgets[kind]
        now = time.monotonic()
        with self._lock:
            if connection not in self._open:
                return  # already released (a message that arrived as it closed)
            spent = self._spent[kind].setdefault(connection, deque())
            spent.append(now)
            while now - spent[0] >= window:
                spent.popleft()
            count = len(spent)
        if count == limit + 1:
            self.events.append((f"viewer-budget-{kind}" if kind != "action" else "viewer-budget", str(client_id)))
            LINES.warning("viewer %s sent %d %s messages in %.0f s: disconnected", _peer(connection), limit + 1, kind,
                          window)
            self._close(connection, CLOSE_VIEWER_BUDGET, "viewers have no controls")

    # ------------------------------------------------------------------ requests
    def _handle(self, connection: ServerConnection, request: Request,
                original: Callable[[ServerConnection, Request], Response | None] | None) -> Response | None:
        hosts = request.headers.get_all("Host")
        if len(hosts) != 1 or not self.host_allowed(hosts[0]):
            return self._refuse(http.HTTPStatus.FORBIDDEN, "host", ascii(hosts[:2]))
        host = hosts[0].lower()
        if request.headers.get("Upgrade", "").lower() == "websocket":
            return self._handshake(connection, request, host)
        served = served_file(request.path)
        query = request_query(request.path)
        path = "" if served is None else f"/{served}"
        page = served == PAGE_FILE
        if path == login_page.LOGIN_PATH:
            return _response(http.HTTPStatus.OK, login_page.login_page(dict(query).get("m", "")),
                             "text/html; charset=utf-8", policy=LOGIN_POLICY)
        if path == login_page.SCRIPT_PATH:
            return _response(http.HTTPStatus.OK, login_page.SCRIPT, "text/javascript; charset=utf-8",
                             policy=LOGIN_POLICY)
        if path == login_page.STYLE_PATH:
            return _response(http.HTTPStatus.OK, login_page.STYLE, "text/css; charset=utf-8", policy=LOGIN_POLICY)
        if path == login_page.SESSION_PATH:
            return self._typed_login(request)
        if page:
            if request.headers.get("Sec-Fetch-Dest", "document") not in ("document", "empty"):
                return self._refuse(http.HTTPStatus.FORBIDDEN, "frame",
                                    ascii(request.headers.get("Sec-Fetch-Dest", "")[:20]), policy=page_policy(host, self.stop_port))
            names = {name for name, _ in query}
            if "token" in names:
                return self._url_login(query)
            if names & set(UNFOLLOWED_PARAMS):
                self.events.append(("unfollowed", ",".join(sorted(names & set(UNFOLLOWED_PARAMS)))))
                return _redirect(_without(query, UNFOLLOWED_PARAMS))
            if not self.viewers and self._cookie_session(request) is None:
                return _redirect(f"{login_page.LOGIN_PATH}?m=required")
        if original is None or served is None:
            return _response(http.HTTPStatus.NOT_FOUND, "not found\n")
        response = original(connection, request)
        if response is not None:
            if page and response.status_code == http.HTTPStatus.OK:
                response = _with_shortcuts(response, self.stop_port)
            _secure(response.headers, page_policy(host, self.stop_port) if page else LOGIN_POLICY)
        return response

    def _handshake(self, connection: ServerConnection, request: Request, host: str) -> Response | None:
        origins = request.headers.get_all("Origin")
        if len(origins) != 1 or origins[0].lower() != f"http://{host}":
            return self._refuse(http.HTTPStatus.FORBIDDEN, "origin", ascii(origins[:2])[:120])
        offered = {p.strip() for value in request.headers.get_all("Sec-WebSocket-Protocol") for p in value.split(",")}
        if f"viser-v{viser.__version__}" not in offered:
            return self._refuse(http.HTTPStatus.BAD_REQUEST, "subprotocol", ascii(sorted(offered)[:3])[:120])
        session = self._cookie_session(request)
        if session is None:
            if not self.viewers:
                return self._refuse(http.HTTPStatus.FORBIDDEN, "no-viewers", _peer(connection))
            with self._lock:
                full = len(self._viewer_connections) >= self.max_viewers
                admitted = not full and self._viewer_admissions.take()
                if admitted:
                    self._viewer_connections.add(connection)
            if full:
                return self._refuse(http.HTTPStatus.SERVICE_UNAVAILABLE, "viewer-cap", _peer(connection))
            if not admitted:
                response = self._refuse(http.HTTPStatus.SERVICE_UNAVAILABLE, "viewer-rate", _peer(connection))
                response.headers["Retry-After"] = str(max(1, round(self._viewer_admissions.wait_s())))
                return response
        else:
            with self._lock:
                self._session_of[connection] = session
        with self._lock:
            self._open.add(connection)
        task = asyncio.get_running_loop().create_task(self._release(connection))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        _GUARDED.add(connection)
        return None

    async def _release(self, connection: ServerConnection) -> None:
        """Once ``connection`` has closed (or failed its handshake): drop it from every table of the guard."""
        try:
            await connection.wait_closed()
        finally:
            with self._lock:
                self._open.discard(connection)
                self._viewer_connections.discard(connection)
                self._session_of.pop(connection, None)
                for ledger in self._spent.values():
                    ledger.pop(connection, None)

    def _cookie_session(self, request: Request) -> Session | None:
        return self.session_from_cookies(request.headers.get_all("Cookie"))

    def session_from_cookies(self, headers: Iterable[str]) -> Session | None:
        """The live operator session named by this console's cookie in ``headers`` (``Cookie`` values)."""
        for header in headers:
            for part in header.split(";"):
                name, _, value = part.strip().partition("=")
                if name == self.cookie_name and value:
                    session = self.sessions.lookup(value)
                    if session is not None:
                        return session
        return None

    def _url_login(self, query: list[tuple[str, str]]) -> Response:
        rest = _without(query, ("token",) + UNFOLLOWED_PARAMS)
        if not self._logins.take():
            self._refuse(http.HTTPStatus.TOO_MANY_REQUESTS, "login-rate", "url")
            return _redirect(f"{login_page.LOGIN_PATH}?m=busy")
        made = self.sessions.login(dict(query).get("token", ""), via="url")
        if made is None:
            self._refuse(http.HTTPStatus.FORBIDDEN, "login", "wrong token (url)")
            return _redirect(f"{login_page.LOGIN_PATH}?m=wrong")
        session, secret = made
        self.events.append(("login", f"{session.label} url"))
        return _redirect(rest, cookie=self._cookie(secret))

    def _typed_login(self, request: Request) -> Response:
        site = request.headers.get("Sec-Fetch-Site", "same-origin")
        if site != "same-origin":
            return self._refuse(http.HTTPStatus.FORBIDDEN, "login", f"from {ascii(site[:20])}")
        if not self._logins.take():
            response = self._refuse(http.HTTPStatus.TOO_MANY_REQUESTS, "login-rate", "typed")
            response.headers["Retry-After"] = str(max(1, round(self._logins.wait_s())))
            return response
        made = self.sessions.login(request.headers.get(login_page.TOKEN_HEADER, ""), via="typed")
        if made is None:
            return self._refuse(http.HTTPStatus.FORBIDDEN, "login", "wrong token (typed)")
        session, secret = made
        self.events.append(("login", f"{session.label} typed"))
        return _response(http.HTTPStatus.NO_CONTENT, "", cookie=self._cookie(secret))

    def _cookie(self, secret: str) -> str:
        return (f"{self.cookie_name}={secret}; Path=/; HttpOnly; SameSite=Strict; "
                f"Max-Age={int(self.sessions.ttl_s)}")

    def host_allowed(self, host: str) -> bool:
        """``host`` (a Host header, or an origin's host and port) names this console: localhost, the bind name
        or an IP literal (a name DNS could re-point is refused)."""
        host = host.strip().lower()
        if host.startswith("["):
            name = host[1:host.find("]")] if "]" in host else ""
        else:
            name, _, port = host.rpartition(":") if ":" in host else (host, "", "")
            if port and not port.isdigit():
                return False
        if name in self._names:
            return True
        try:
            ipaddress.ip_address(name)  # an IP literal cannot be re-pointed by DNS
            return True
        except ValueError:
            return False

    def _refuse(self, status: http.HTTPStatus, kind: str, detail: str, policy: str = LOGIN_POLICY) -> Response:
        self.events.append((kind, detail))
        LINES.warning("refused (%s %d): %s", kind, status.value, detail)
        return _response(status, f"{status.phrase}\n", policy=policy)


def _with_shortcuts(response: Response, stop_port: int | None) -> Response:
    """viser's page ``response`` with the console's page script in it (same encoding, new length)."""
    gzipped = response.headers.get("Content-Encoding", "identity") == "gzip"
    body = _page_with_shortcuts(bytes(response.body), gzipped, stop_port)
    headers = Headers(response.headers)
    del headers["Content-Length"]  # websockets' Headers add a value on assignment: replace it
    headers["Content-Length"] = str(len(body))
    return Response(response.status_code, response.reason_phrase, headers, body)


@functools.lru_cache(maxsize=8)
def _page_with_shortcuts(body: bytes, gzipped: bool, stop_port: int | None) -> bytes:
    """``body`` (viser's page, gzip-compressed or not) with :data:`shortcuts.SCRIPT` in its head; viser serves
    the same cached bytes each time, so this runs once per encoding (and E-STOP endpoint)."""
    if not gzipped:
        return shortcuts.with_shortcuts(body, stop_port)
    return gzip.compress(shortcuts.with_shortcuts(gzip.decompress(body), stop_port))


def _without(query: list[tuple[str, str]], names: tuple[str, ...]) -> str:
    rest = [(k, v) for k, v in query if k not in names]
    return "/" + (f"?{urlencode(rest)}" if rest else "")


def _secure(headers: Headers, policy: str) -> None:
    headers["Content-Security-Policy"] = policy
    headers["X-Frame-Options"] = "DENY"
    headers["X-Content-Type-Options"] = "nosniff"
    headers["Referrer-Policy"] = "no-referrer"
    headers["Cache-Control"] = "no-store"
    headers["Cross-Origin-Resource-Policy"] = "same-origin"


def _response(status: http.HTTPStatus, body: str, content_type: str = "text/plain; charset=utf-8", *,
              policy: str = LOGIN_POLICY, cookie: str | None = None) -> Response:
    payload = body.encode()
    headers = Headers()
    headers["Content-Type"] = content_type
    headers["Content-Length"] = str(len(payload))
    _secure(headers, policy)
    if cookie is not None:
        headers["Set-Cookie"] = cookie
    return Response(status.value, status.phrase, headers, payload)


def _redirect(location: str, *, cookie: str | None = None) -> Response:
    response = _response(http.HTTPStatus.SEE_OTHER, "", cookie=cookie)
    response.headers["Location"] = location
    return response
