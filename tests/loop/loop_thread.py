"""One step of a loop on a thread of its own, for tests that decide at its gates from the test's thread."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def one_step_on_a_thread(loop) -> Iterator[threading.Thread]:
    """Run ``loop.step()`` on the ``dissection-loop`` thread; yields that thread. At the end the loop is
    emergency-stopped (a gate still waiting lets go), the thread joined and the loop's events closed."""
    worker = threading.Thread(target=loop.step, name="dissection-loop")
    worker.start()
    try:
        yield worker
    finally:
        loop.emergency_stop()
        worker.join(timeout=30)
        loop.events.close()
