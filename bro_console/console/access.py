"""Operator token: only a browser that presents it gets the control panel; every other one is a viewer.

viser has no authentication and accepts websocket connections from any origin, so the console gates its
controls itself. The token (``secrets.token_urlsafe``) is printed once at start, Jupyter-style, as
``http://127.0.0.1:8080/?token=...``. A browser presents it in one of two ways:

1. typed into the "Operator token" field of the login panel every new tab shows (clicking "Unlock
   controls" with the field empty retries the token the tab already holds);
2. opened with ``?token=...`` in the URL: a tiny script in the login panel copies the query parameter
   into the tab's ``localStorage`` and strips it from the address bar; the server reads it back through
   ``client.local_storage``. A token accepted once is kept there, so a reload reconnects as operator.

All controls are client-scoped GUI elements (``client.gui``) that are only created for clients that passed
the check, so a viewer's page holds no control at all, and viser routes GUI messages per client, so a
viewer cannot trigger another tab's controls. The check uses ``secrets.compare_digest``.
"""

from __future__ import annotations

import secrets
import threading
import time
from typing import Callable

import viser

STORAGE_KEY = "bro_console_operator_token"
_HANDSHAKE_KEY = "bro_console_login"
_PROBE_KEY = "bro_console_probe"

# Runs from the login panel's HTML (viser renders GUI HTML with innerHTML, so an onerror handler is the way
# to run a line of script). It finds the namespace prefix viser's localStorage API uses (from the probe key
# the server sets just before), moves ?token= from the address bar into localStorage, then reports the token
# the tab holds (or "") under a handshake key the server cleared just before, so a stale value cannot race it.
_URL_TOKEN_SNIPPET = (
    '<img alt="" style="display:none" src="data:image/gif;base64,invalid" onerror="'
    f"var P='',K='{_PROBE_KEY}';Object.keys(localStorage).forEach(function(k){{"
    "if(k.slice(-K.length)===K){P=k.slice(0,k.length-K.length);}});"
    "var p=new URLSearchParams(window.location.search);var t=p.get('token');"
    f"if(t){{localStorage.setItem(P+'{STORAGE_KEY}',t);p.delete('token');"
    "var s=p.toString();window.history.replaceState(null,'',window.location.pathname+(s?'?'+s:''));}"
    f"localStorage.setItem(P+'{_HANDSHAKE_KEY}',localStorage.getItem(P+'{STORAGE_KEY}')||'');"
    '">'
)


def new_token() -> str:
    """A fresh operator token: 32 random bytes, URL-safe base64 (43 characters)."""
    return secrets.token_urlsafe(32)


def operator_url(host: str, port: int, token: str) -> str:
    """The URL that opens the console as operator, e.g. ``http://127.0.0.1:8080/?token=...``."""
    return f"http://{host}:{port}/?token={token}"


class AccessGate:
    """Decides, per connected browser, operator or viewer, and tells the caller.

    Args:
        server: the viser server.
        token: the operator token (see :func:`new_token`).
        on_operator: called with the client handle once a client has presented the token (build its controls).
        on_viewer: called with the client handle when a client connects (before any token check).
        storage_wait_s: how long to wait for a tab's localStorage to report a token at connect time.
    """

    def __init__(self, server: viser.ViserServer, token: str, *,
                 on_operator: Callable[[viser.ClientHandle], None],
                 on_viewer: Callable[[viser.ClientHandle], None] | None = None,
                 storage_wait_s: float = 10.0) -> None:
        if len(token) < 16:
            raise ValueError(f"token must be at least 16 characters, got {len(token)}")
        self._server = server
        self._token = token
        self._on_operator = on_operator
        self._on_viewer = on_viewer
        self._storage_wait_s = storage_wait_s
        self._operators: set[int] = set()
        self._lock = threading.Lock()
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    def check(self, candidate: str) -> bool:
        """Whether ``candidate`` is the operator token (constant-time comparison)."""
        return secrets.compare_digest(candidate.strip().encode(), self._token.encode())

    def is_operator(self, client_id: int) -> bool:
        """Whether the client with id ``client_id`` has presented the token."""
        with self._lock:
            return client_id in self._operators

    @property
    def operator_ids(self) -> frozenset[int]:
        """Ids of the connected clients that have presented the token."""
        with self._lock:
            return frozenset(self._operators)

    def _connect(self, client: viser.ClientHandle) -> None:
        if self._on_viewer is not None:
            self._on_viewer(client)
        client.local_storage.set_item(_PROBE_KEY, "1")
        client.local_storage.remove_item(_HANDSHAKE_KEY)
        with client.gui.add_folder("Operator login", order=-100) as folder:
            client.gui.add_html(_URL_TOKEN_SNIPPET)
            field = client.gui.add_text("Operator token", "", hint="Paste the token printed at start.")
            unlock = client.gui.add_button("Unlock controls", icon=viser.Icon.LOCK_OPEN)
            message = client.gui.add_markdown("Viewing only: no token presented.")

        def grant() -> None:
            with self._lock:
                if client.client_id in self._operators:
                    return
                self._operators.add(client.client_id)
            folder.remove()
            self._on_operator(client)

        @unlock.on_click
        def _(event: viser.GuiEvent) -> None:
            # An empty field retries the token the tab already holds (?token= or an earlier login).
            typed = field.value.strip()
            candidate = typed or self._stored_token(client, wait_s=2.0) or ""
            if candidate and self.check(candidate):
                client.local_storage.set_item(STORAGE_KEY, candidate)
                grant()
            else:
                field.value = ""  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
                message.content = "**Wrong token.** Viewing only."

        stored = self._stored_token(client)
        if stored and self.check(stored):
            grant()

    def _stored_token(self, client: viser.ClientHandle, *, wait_s: float | None = None) -> str | None:
        """The token the tab reports through the login snippet, waiting up to ``wait_s`` (default
        ``storage_wait_s``) for it."""
        deadline = time.monotonic() + (self._storage_wait_s if wait_s is None else wait_s)
        while time.monotonic() < deadline:
            try:
                value = client.local_storage.get_item(_HANDSHAKE_KEY, timeout=max(0.1, deadline - time.monotonic()))
            except (TimeoutError, RuntimeError):
                return None
            if value is not None:
                return value
            time.sleep(0.1)
        return None

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._operators.discard(client.client_id)
