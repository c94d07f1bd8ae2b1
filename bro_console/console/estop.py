"""The EMERGENCY STOP's own path: from viser's event loop straight to a thread that does nothing else.

Every other operator action runs on viser's shared worker pool. The E-STOP button's click is instead
handled by an ``async`` callback, which viser runs inline on its event loop (no pool); the callback only
puts the tab's id into a queue that this line's thread, ``console-estop``, drains. Nothing else is ever
queued there, so no other action, slow or stuck, can delay a stop. Presses waiting together are handled
once (stopping is idempotent).
"""

from __future__ import annotations

import logging
import queue
import threading
from typing import Callable

LOG = logging.getLogger(__name__)


class EmergencyStopLine:
    """A dedicated thread that calls ``act(client_id)`` for each E-STOP press.

    Args:
        act: stops the robot (e.g. hands an ``EmergencyStop`` command to the controller, which latches the
            loop and halts the driver on this thread).
    """

    def __init__(self, act: Callable[[int], None]) -> None:
        self._act = act
        self._presses: queue.SimpleQueue[int | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="console-estop", daemon=True)
        self._thread.start()

    def press(self, client_id: int) -> None:
        """Record a press by tab ``client_id``; never blocks (safe on viser's event loop)."""
        self._presses.put(client_id)

    def close(self) -> None:
        """End the thread after the presses already queued."""
        self._presses.put(None)

    def _run(self) -> None:
        while True:
            first = self._presses.get()
            if first is None:
                return
            closing = False
            try:
                while True:  # presses that arrived meanwhile: one stop is enough
                    if self._presses.get_nowait() is None:
                        closing = True
            except queue.Empty:
                pass
            try:
                self._act(first)
            except Exception:
                LOG.exception("emergency stop from tab %d failed", first)
            if closing:
                return
