"""Keyboard shortcuts of the operator's buttons: Esc for the EMERGENCY STOP, A for Approve, S for Skip.

viser's GUI has no key bindings, so the console's page carries one small script of its own
(:data:`SCRIPT`), put into viser's page by :mod:`~bro_console.console.web_guard` and allowed by the page's
Content-Security-Policy by its hash (:data:`SCRIPT_HASH`), like viser's own bootstrap. It listens on the
window in the capture phase, so a key works wherever the focus is (the 3D view, a panel, nothing): it finds
the enabled button whose text starts with the shortcut's button name and clicks it, exactly as a mouse
click would (the E-STOP's click then takes its own line, see ``app.py``). Esc works even while typing in a
field; A and S do nothing while a field, a slider or a menu has the focus (they are letters one types).
A viewer's page has no such buttons: its keys do nothing.

Each button shows its key in its label (:attr:`Shortcut.label`), so the shortcut is discoverable.

The same script sends every E-STOP press (the pointer going down on the button, or Esc) a second way: ``POST /_bro/estop``
to the console's E-STOP endpoint (:mod:`~bro_console.console.stop_endpoint`, whose port the page carries in
``<meta name="bro-estop-port">``), which does not wait for viser's event loop. When the endpoint confirms
(204: the loop has latched the stop), the page shows :data:`CONFIRMED_TEXT` at once, whatever viser's own
status line is still waiting behind.
"""

from __future__ import annotations

import base64
import hashlib
import json
from dataclasses import dataclass

from bro_console.console.estop import STOPPED_STATUS


@dataclass(frozen=True)
class Shortcut:
    """One key that clicks one operator button.

    Attributes:
        key: the ``KeyboardEvent.key`` it answers (a letter in lower case).
        key_name: the key as the button shows it ("Esc", "A").
        button: the button's name, without the key (what the page script looks for).
        in_fields: it also works while the focus is in a text field (the E-STOP).
    """

    key: str
    key_name: str
    button: str
    in_fields: bool = False

    @property
    def label(self) -> str:
        """The button's label: its name and its key, "Approve (A)"."""
        return f"{self.button} ({self.key_name})"


EMERGENCY_STOP = Shortcut("Escape", "Esc", "EMERGENCY STOP", in_fields=True)
APPROVE = Shortcut("a", "A", "Approve")
SKIP = Shortcut("s", "S", "Skip")
SHORTCUTS = (EMERGENCY_STOP, APPROVE, SKIP)

_TEMPLATE = """"use strict";
(() => {
  const shortcuts = %s;
  const typing = (el) => el instanceof Element &&
    el.closest("input, textarea, select, [contenteditable=true], [role=slider], [role=combobox], [role=listbox]") !== null;
  window.addEventListener("keydown", (event) => {
    const key = event.key.length === 1 ? event.key.toLowerCase() : event.key;
    const shortcut = shortcuts.find((s) => s.key === key);
    if (shortcut === undefined || event.repeat) return;
    if (!shortcut.in_fields && (event.ctrlKey || event.metaKey || event.altKey || typing(document.activeElement))) return;
    const buttons = [...document.querySelectorAll("button")].filter(
      (b) => !b.disabled && b.textContent.trim().startsWith(shortcut.button));
    const button = buttons.find((b) => b.offsetParent !== null) || buttons[0];
    if (button === undefined) return;
    event.preventDefault();
    event.stopPropagation();
    button.click();
  }, true);
  const stopPort = () => {
    const meta = document.querySelector('meta[name="bro-estop-port"]');
    return meta === null ? null : meta.getAttribute("content");
  };
  const confirmed = () => {
    let note = document.getElementById("bro-estop-confirmed");
    if (note === null) {
      note = document.createElement("div");
      note.id = "bro-estop-confirmed";
      note.setAttribute("role", "alert");
      note.style.cssText = "position:fixed;top:8px;left:50%%;transform:translateX(-50%%);z-index:2147483647;" +
        "background:#b00020;color:#fff;font:600 15px sans-serif;padding:8px 14px;border-radius:6px;pointer-events:none";
      document.body.appendChild(note);
    }
    note.textContent = %s;
    clearTimeout(note.hideTimer);
    note.hideTimer = setTimeout(() => note.remove(), 8000);
  };
  let sentAt = -Infinity;
  const sideStop = (event) => {
    const button = event.target instanceof Element ? event.target.closest("button") : null;
    const port = stopPort();
    if (button === null || button.disabled || port === null || !button.textContent.trim().startsWith(%s)) return;
    if (event.timeStamp - sentAt < 1000) return;  // the click that follows this press's pointerdown
    sentAt = event.timeStamp;
    const url = new URL("/_bro/estop", window.location.href);
    url.port = port;
    fetch(url, {method: "POST", credentials: "include", cache: "no-store", keepalive: true, body: "stop"})
      .then((answer) => { if (answer.status === 204) confirmed(); }, () => {});
  };
  window.addEventListener("pointerdown", sideStop, true);  // a stop acts on the press, as a physical one does
  window.addEventListener("click", sideStop, true);  // Esc, and a click without a pointer
})();
"""

CONFIRMED_TEXT = f"{STOPPED_STATUS} (confirmed by the console)"
"""What the page shows once the E-STOP endpoint has confirmed a press."""

SCRIPT = _TEMPLATE % (json.dumps([{"key": s.key, "button": s.button, "in_fields": s.in_fields} for s in SHORTCUTS]),
                      json.dumps(CONFIRMED_TEXT), json.dumps(EMERGENCY_STOP.button))
"""The page script (inline, allowed by :data:`SCRIPT_HASH`)."""
SCRIPT_HASH = f"'sha256-{base64.b64encode(hashlib.sha256(SCRIPT.encode()).digest()).decode()}'"
"""The CSP source that allows :data:`SCRIPT`."""


def with_shortcuts(page: bytes, stop_port: int | None = None) -> bytes:
    """viser's page (HTML, UTF-8) with :data:`SCRIPT` as the first element of its ``<head>`` (after the
    ``<meta name="bro-estop-port">`` naming ``stop_port``, the E-STOP endpoint's port, if there is one).

    Raises:
        ValueError: the page has no ``<head>`` (viser's build changed): the console refuses to guess.
    """
    head = page.find(b"<head>")
    if head < 0:
        raise ValueError("viser's page has no <head>: its build changed; cannot add the keyboard shortcuts")
    at = head + len(b"<head>")
    meta = b"" if stop_port is None else f'<meta name="bro-estop-port" content="{int(stop_port)}">'.encode()
    return page[:at] + meta + b"<script>" + SCRIPT.encode() + b"</script>" + page[at:]
