"""The EMERGENCY STOP's own line: every press, from either of its two paths, to a thread that does nothing else.

Every other operator action runs on viser's shared worker pool. An E-STOP press comes two ways, and both only
put a :class:`Press` into the queue that this line's thread, ``console-estop``, drains:

- viser's: the button's click is handled by an ``async`` callback, which viser runs inline on its event
  loop (no pool);
- the page's own: ``POST /_bro/estop`` to :mod:`~bro_console.console.stop_endpoint`, served on threads of its
  own, so a press gets through while viser's event loop is busy (issue 24).

Nothing else is ever queued here, so no other action, slow or stuck, can delay a stop. Presses waiting
together are handled once (stopping is idempotent); each press's ``latched`` event is set once the stop is
done, never when it failed (the endpoint's answer waits for it).
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass, field
from typing import Callable

LOG = logging.getLogger(__name__)

STOPPED_STATUS = "EMERGENCY STOP - the arm is halted"
"""How the console says that the E-STOP has stopped the arm (the status line, the page's confirmation)."""


@dataclass(frozen=True)
class Press:
    """One E-STOP press.

    Attributes:
        client_id: the viser tab it came from (None: through the E-STOP endpoint, which knows the operator
            session but not the tab).
        session: the operator session's label, when the path knows it ("" otherwise: the line's ``act``
            looks it up from the tab).
        latched: set once the stop has been carried out (None: nobody waits for it).
    """

    client_id: int | None
    session: str = ""
    latched: threading.Event | None = field(default=None, compare=False)


class EmergencyStopLine:
    """A dedicated thread that calls ``act(press)`` for each E-STOP :class:`Press` (coalesced).

    Args:
        act: stops the robot (e.g. hands an ``EmergencyStop`` command to the controller, which latches the
            loop and halts the driver on this thread).
    """

    def __init__(self, act: Callable[[Press], None]) -> None:
        self._act = act
        self._presses: queue.SimpleQueue[Press | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="console-estop", daemon=True)
        self._thread.start()

    def press(self, press: Press) -> None:
        """Record ``press``; never blocks (safe on viser's event loop)."""
        self._presses.put(press)

    def close(self) -> None:
        """End the thread after the presses already queued."""
        self._presses.put(None)

    def _run(self) -> None:
        while True:
            first = self._presses.get()
            if first is None:
                return
            waiting, closing = [first], False
            try:
                while True:  # presses that arrived meanwhile: one stop is enough
                    more = self._presses.get_nowait()
                    if more is None:
                        closing = True
                    else:
                        waiting.append(more)
            except queue.Empty:
                pass
            try:
                self._act(first)
            except Exception:  # never latched: whoever waits for the press hears "not confirmed"
                LOG.exception("emergency stop from %s failed", first)
            else:
                for press in waiting:
                    if press.latched is not None:
                        press.latched.set()
            if closing:
                return
