"""Loop events and a publisher that never blocks the loop on its subscribers.

Each subscriber gets its own bounded queue drained by its own daemon thread: a slow console or log
falls behind (oldest events dropped, counted) but cannot stall a retraction.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

LOG = logging.getLogger(__name__)

EVENT_KINDS = ("state", "proposal", "observation", "posterior", "step", "decision", "refused", "fault", "finished")


@dataclass(frozen=True)
class LoopEvent:
    """One thing that happened in the loop.

    Attributes:
        kind: one of :data:`EVENT_KINDS`.
        step: step index it belongs to.
        data: payload (state name, a proposal, a StepRecord, a refusal reason, ...).
    """

    kind: str
    step: int
    data: dict[str, Any] = field(default_factory=dict)


class _Subscriber:
    def __init__(self, callback: Callable[[LoopEvent], None], maxsize: int) -> None:
        self.callback = callback
        self.queue: queue.Queue[LoopEvent | None] = queue.Queue(maxsize=maxsize)
        self.dropped = 0
        self.thread = threading.Thread(target=self._drain, daemon=True, name="loop-event-subscriber")
        self.thread.start()

    def _drain(self) -> None:
        while (event := self.queue.get()) is not None:
            try:
                self.callback(event)
            except Exception:  # a broken subscriber must not take the loop down
                LOG.exception("loop event subscriber failed on %s", event.kind)

    def offer(self, event: LoopEvent) -> None:
        while True:
            try:
                self.queue.put_nowait(event)
                return
            except queue.Full:
                try:
                    self.queue.get_nowait()
                    self.dropped += 1
                except queue.Empty:
                    pass


class EventBus:
    """Publish/subscribe for :class:`LoopEvent`; ``publish`` returns at once."""

    def __init__(self, maxsize: int = 256) -> None:
        self._maxsize = maxsize
        self._subscribers: list[_Subscriber] = []
        self._lock = threading.Lock()

    def subscribe(self, callback: Callable[[LoopEvent], None]) -> Callable[[], None]:
        """Deliver every later event to ``callback`` (on its own thread); returns an unsubscribe function."""
        subscriber = _Subscriber(callback, self._maxsize)
        with self._lock:
            self._subscribers.append(subscriber)

        def unsubscribe() -> None:
            with self._lock:
                if subscriber in self._subscribers:
                    self._subscribers.remove(subscriber)
            subscriber.queue.put(None)

        return unsubscribe

    def publish(self, event: LoopEvent) -> None:
        """Queue ``event`` for every subscriber without waiting for any of them."""
        with self._lock:
            subscribers = list(self._subscribers)
        for subscriber in subscribers:
            subscriber.offer(event)

    def close(self) -> None:
        """Stop every subscriber thread after it has delivered what is queued."""
        with self._lock:
            subscribers, self._subscribers = self._subscribers, []
        for subscriber in subscribers:
            subscriber.queue.put(None)
        for subscriber in subscribers:
            subscriber.thread.join(timeout=5.0)
