"""Who may drive the robot: the operator token, login sessions, and the per-tab operator/viewer decision.

The token (``secrets.token_urlsafe``) is printed once at start, Jupyter-style, as
``http://127.0.0.1:8080/?token=...``. It is only ever *presented*, never stored in the browser: opening that
URL, or typing the token into the console's login page (``/_bro/login``), makes the server create a
:class:`Session` and answer with an HttpOnly, SameSite=Strict cookie holding the session's random secret
(see :mod:`bro_console.console.web_guard`, which also strips the token from the address bar by a redirect).
The token is compared in constant time and never reaches the store, exports, viewers or process arguments.

A session ends on logout (the "Log out" button of the operator panel) or when it expires (absolute
lifetime, 12 h by default, checked on the server); every tab of an ended session is disconnected and
reconnects as a viewer. Each websocket connection is a tab: :class:`AccessGate` looks up the session its
handshake carried and builds that tab's control panel only for a live session, so a viewer's page holds no
control at all, and viser routes GUI messages per client, so a viewer cannot trigger another tab's controls.
"""

from __future__ import annotations

import hashlib
import logging
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import viser

if TYPE_CHECKING:
    from bro_console.console.web_guard import WebGuard

DEFAULT_SESSION_TTL_S = 12 * 3600.0
LOG = logging.getLogger("bro_console.console.web_guard")
"""The console's access log (the front door's refusals, closed connections, failed tab set-ups)."""


class RateLimitedLog:
    """At most ``lines`` log lines per ``window_s``; the count of the ones held back is logged next."""

    def __init__(self, logger: logging.Logger, lines: int = 10, window_s: float = 10.0) -> None:
        self._logger, self._lines, self._window = logger, lines, window_s
        self._start, self._count, self._held = 0.0, 0, 0
        self._lock = threading.Lock()

    def warning(self, message: str, *args: object) -> None:
        with self._lock:
            now = time.monotonic()
            if now - self._start > self._window:
                if self._held:
                    self._logger.warning("%d similar lines held back in the last %.0f s", self._held, self._window)
                self._start, self._count, self._held = now, 0, 0
            self._count += 1
            if self._count > self._lines:
                self._held += 1
                return
        self._logger.warning(message, *args)


LINES = RateLimitedLog(LOG)
"""The access log, at most 10 lines per 10 s: what a client causes never floods it."""


def new_token() -> str:
    """A fresh operator token: 32 random bytes, URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(32)


def operator_url(host: str, port: int, token: str) -> str:
    """The URL that opens the console as operator, e.g. ``http://127.0.0.1:8080/?token=...``."""
    return f"http://{host}:{port}/?token={token}"


class TokenBucket:
    """A thread-safe token bucket: at most ``capacity`` events at once, refilled at ``per_s`` per second.

    Args:
        capacity: burst size.  per_s: sustained rate.  clock: monotonic seconds (tests pass their own).
    """

    def __init__(self, capacity: float, per_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.capacity, self.per_s, self._clock = float(capacity), float(per_s), clock
        self._level, self._at = float(capacity), clock()
        self._lock = threading.Lock()

    def take(self) -> bool:
        """Spend one token if there is one."""
        with self._lock:
            now = self._clock()
            self._level = min(self.capacity, self._level + (now - self._at) * self.per_s)
            self._at = now
            if self._level >= 1.0:
                self._level -= 1.0
                return True
            return False

    def wait_s(self) -> float:
        """Seconds until the next token."""
        with self._lock:
            return max(0.0, (1.0 - self._level) / self.per_s)


@dataclass(frozen=True)
class Session:
    """One operator login.

    Attributes:
        label: public, random name of the session (``op-`` and 8 hex digits): stored with every decision
            made in it, shown in its panel; it is not the cookie and grants nothing.
        created: wall-clock time of the login (s since the epoch).
        expires_at: monotonic time at which the server ends the session.
        via: how the token was presented: "url" (the printed URL) or "typed" (the login page).
    """

    label: str
    created: float
    expires_at: float
    via: str


class SessionRegistry:
    """The operator token and the live sessions (server side only).

    Args:
        token: the operator token (at least 16 characters).
        ttl_s: absolute lifetime of a session.
        max_sessions: live sessions kept; a new login beyond it ends the oldest.
        clock: monotonic seconds (tests pass their own).
    """

    def __init__(self, token: str, *, ttl_s: float = DEFAULT_SESSION_TTL_S, max_sessions: int = 16,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if len(token) < 16:
            raise ValueError(f"token must be at least 16 characters, got {len(token)}")
        if ttl_s <= 0:
            raise ValueError(f"ttl_s must be positive, got {ttl_s}")
        self._token = token.encode()
        self.ttl_s = float(ttl_s)
        self._max = max_sessions
        self._clock = clock
        self._by_digest: dict[bytes, Session] = {}
        self._order: deque[bytes] = deque()
        self._lock = threading.Lock()

    def check(self, candidate: str) -> bool:
        """Whether ``candidate`` is the operator token (constant-time comparison; surrounding blanks ignored)."""
        return secrets.compare_digest(candidate.strip().encode(), self._token)

    def login(self, candidate: str, *, via: str) -> tuple[Session, str] | None:
        """A new session and its cookie secret if ``candidate`` is the token, else None."""
        if not self.check(candidate):
            return None
        secret = secrets.token_urlsafe(32)
        session = Session(f"op-{secrets.token_hex(4)}", time.time(), self._clock() + self.ttl_s, via)
        digest = _digest(secret)
        with self._lock:
            self._by_digest[digest] = session
            self._order.append(digest)
            while len(self._order) > self._max:
                self._by_digest.pop(self._order.popleft(), None)
        return session, secret

    def lookup(self, secret: str) -> Session | None:
        """The live session whose cookie secret is ``secret`` (None: unknown, ended or expired)."""
        digest = _digest(secret)
        with self._lock:
            session = self._by_digest.get(digest)
            if session is not None and session.expires_at <= self._clock():
                self._by_digest.pop(digest, None)
                return None
            return session

    def is_live(self, label: str) -> bool:
        """Whether the session named ``label`` has neither ended nor expired."""
        now = self._clock()
        with self._lock:
            return any(s.label == label and s.expires_at > now for s in self._by_digest.values())

    def end(self, label: str) -> bool:
        """End the session named ``label`` (logout); whether it was live."""
        with self._lock:
            digests = [d for d, s in self._by_digest.items() if s.label == label]
            for d in digests:
                del self._by_digest[d]
            return bool(digests)

    def expire(self) -> list[str]:
        """Drop the sessions past their lifetime; their labels."""
        now = self._clock()
        with self._lock:
            gone = [d for d, s in self._by_digest.items() if s.expires_at <= now]
            return [self._by_digest.pop(d).label for d in gone]

    @property
    def labels(self) -> frozenset[str]:
        """Labels of the sessions held (expired ones until the next :meth:`expire`)."""
        with self._lock:
            return frozenset(s.label for s in self._by_digest.values())


def _digest(secret: str) -> bytes:
    return hashlib.sha256(secret.encode()).digest()


class AccessGate:
    """Decides, per connected tab, operator or viewer, from the session its websocket handshake carried.

    Args:
        server: the viser server started by ``guard``.
        guard: the console's :class:`~bro_console.console.web_guard.WebGuard`.
        on_operator: called with the client handle and its session when an operator tab connects (build its
            controls).
        on_viewer: called with the client handle when a tab without a live session connects.
        on_leave: called with the client handle when a tab that was built disconnects (forget its state).

    ``on_operator``/``on_viewer`` and ``on_leave`` never overlap and never run for a tab that has already
    gone (see :meth:`_connect`).
    """

    def __init__(self, server: viser.ViserServer, guard: "WebGuard", *,
                 on_operator: Callable[[viser.ClientHandle, Session], None],
                 on_viewer: Callable[[viser.ClientHandle], None] | None = None,
                 on_leave: Callable[[viser.ClientHandle], None] | None = None) -> None:
        self._server = server
        self._guard = guard
        self._on_operator = on_operator
        self._on_viewer = on_viewer
        self._on_leave = on_leave
        self._operators: dict[int, Session] = {}
        self._lock = threading.Lock()
        self._lifecycle = threading.Lock()
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    def check(self, candidate: str) -> bool:
        """Whether ``candidate`` is the operator token (constant-time comparison)."""
        return self._guard.sessions.check(candidate)

    def is_operator(self, client_id: int) -> bool:
        """Whether the tab ``client_id`` belongs to a live operator session."""
        return self.session(client_id) is not None

    def session(self, client_id: int) -> Session | None:
        """The live session of tab ``client_id`` (None: a viewer, or its session ended)."""
        with self._lock:
            session = self._operators.get(client_id)
        if session is None or not self._guard.sessions.is_live(session.label):
            return None
        return session

    @property
    def operator_ids(self) -> frozenset[int]:
        """Ids of the connected tabs of live operator sessions."""
        with self._lock:
            ids = tuple(self._operators)
        return frozenset(i for i in ids if self.session(i) is not None)

    def connection_tables(self) -> dict[str, int]:
        """Entries of the gate's per-tab table (for leak tests: 0 once every tab has gone)."""
        with self._lock:
            return {"operators": len(self._operators)}

    def _connect(self, client: viser.ClientHandle) -> None:
        """On a viser worker thread: build the tab of ``client`` (viewer or operator), decided from what its
        handshake carried, waiting on nothing.

        Arriving and leaving are one owner's operations: both run under ``_lifecycle``, and a tab that
        viser no longer lists (it closed before this ran; viser unlists a client before its disconnect
        callbacks) is not built, so nothing of it is left behind. A failure is one rate-limited log line.
        """
        with self._lifecycle:
            if client.client_id not in self._server.get_clients():
                return
            try:
                self._build(client)
            except Exception as error:  # never a traceback through viser's worker pool
                LINES.warning("could not set up tab %d: %s: %s", client.client_id, type(error).__name__,
                              ascii(str(error)[:100]))
                self._leave(client)

    def _build(self, client: viser.ClientHandle) -> None:
        session = self._guard.session_of(client.client_id)
        if session is None:
            self._show_login(client)
            if self._on_viewer is not None:
                self._on_viewer(client)
            return
        with self._lock:
            self._operators[client.client_id] = session
        self._show_session(client, session)
        self._on_operator(client, session)

    def _show_login(self, client: viser.ClientHandle) -> None:
        with client.gui.add_folder("Operator login", order=-100):
            client.gui.add_markdown("Viewing only. [Log in as operator](/_bro/login) with the token printed "
                                    "when the console started.")

    def _show_session(self, client: viser.ClientHandle, session: Session) -> None:
        ends = time.strftime("%H:%M", time.localtime(session.created + self._guard.sessions.ttl_s))
        with client.gui.add_folder("Operator session", order=900, expand_by_default=False):
            client.gui.add_markdown(f"Session `{session.label}`, tab {client.client_id}; ends at {ends}.")
            logout = client.gui.add_button("Log out", icon=viser.Icon.LOGOUT)

        @logout.on_click
        def _(_event: viser.GuiEvent) -> None:
            self._guard.end_session(session.label)

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lifecycle:
            try:
                self._leave(client)
            except Exception as error:
                LINES.warning("could not tear down tab %d: %s: %s", client.client_id, type(error).__name__,
                              ascii(str(error)[:100]))

    def _leave(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._operators.pop(client.client_id, None)
        if self._on_leave is not None:
            self._on_leave(client)
