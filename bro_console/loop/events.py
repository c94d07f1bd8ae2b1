"""Loop events (frozen dataclasses, one per kind of thing that happens) and a publisher that never blocks
the loop on its subscribers.

Each subscriber gets its own bounded queue drained by its own daemon thread: a slow console or log
falls behind but cannot stall a retraction. A full queue drops its oldest motion frame (a newer one shows
the same retraction further on), and only when it holds none its oldest event; drops are counted.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Union

import numpy as np

from bro_console.loop.array_types import Floats, Mask
from bro_console.camera.frames import RGBDFrame
from bro_console.loop.arm_drawing import MotionPicture
from bro_console.loop.gates import Decision, GateProposal
from bro_console.records import Gate, StepRecord

LOG = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class StateChanged:
    """The loop entered ``state`` (one of :data:`bro_console.loop.engine.STATES`) at step ``step``."""

    step: int
    state: str


@dataclass(frozen=True, eq=False)
class ProposalOpened:
    """A gate opened on ``proposal``, or its proposal changed (an accepted override or revert).

    Attributes:
        gate: "retraction", "incision" or "cut" (the operator cuts by hand and confirms: a cut request).
        gate_id, revision: the proposal id a decision must name.
        overridden: the proposal is an operator's override.
    """

    step: int
    gate: Gate
    gate_id: int
    revision: int
    proposal: GateProposal
    overridden: bool = False


@dataclass(frozen=True, eq=False)
class Observed:
    """A checked observation: the frame and the (segmented) cloud P_t, (n, 3) metres, scene frame."""

    step: int
    frame: RGBDFrame
    cloud: Floats


@dataclass(frozen=True, eq=False)
class PosteriorReady:
    """This step's posterior after the map update: mu_f (N,), diag Sigma_f (N,) and the points seen (N,)."""

    step: int
    mu: Floats
    cov_diag: Floats
    visible: Mask


@dataclass(frozen=True, eq=False)
class GateDecided:
    """Gate ``gate`` closed with ``decision``."""

    step: int
    gate: Gate
    decision: Decision


@dataclass(frozen=True, eq=False)
class DecisionRefused:
    """The loop refused ``decision`` (the proposal stays pending)."""

    step: int
    decision: Decision
    reason: str


@dataclass(frozen=True, eq=False)
class StepCommitted:
    """Step ``step`` was stored (in ``store_seconds``) and committed."""

    step: int
    record: StepRecord
    store_seconds: float


@dataclass(frozen=True, eq=False)
class Faulted:
    """Step ``step`` was not completed; nothing of it was committed."""

    step: int
    reason: str


@dataclass(frozen=True, eq=False)
class Finished:
    """The dissection is over (``discs_left``: attachment discs still attached, where known)."""

    step: int
    discs_left: int | None


@dataclass(frozen=True, eq=False)
class MotionFramed:
    """One settled load step of a simulated retraction, as drawn, while the solve goes on (published on
    the solver's thread)."""

    step: int
    picture: MotionPicture


LoopEvent = Union[StateChanged, ProposalOpened, Observed, PosteriorReady, GateDecided, DecisionRefused,
                  StepCommitted, Faulted, Finished, MotionFramed]
"""Everything a subscriber hears from the loop: frozen, typed, each with the step it belongs to."""


class _Subscriber:
    def __init__(self, callback: Callable[[LoopEvent], None], maxsize: int) -> None:
        self.callback = callback
        self.maxsize = maxsize
        self.dropped = 0
        self._events: deque[LoopEvent] = deque()
        self._ready = threading.Condition()
        self._stopping = False
        self.thread = threading.Thread(target=self._drain, daemon=True, name="loop-event-subscriber")
        self.thread.start()

    def _drain(self) -> None:
        while True:
            with self._ready:
                self._ready.wait_for(lambda: self._events or self._stopping)
                if not self._events:
                    return
                event = self._events.popleft()
            try:
                self.callback(event)
            except Exception:  # a broken subscriber must not take the loop down
                LOG.exception("loop event subscriber failed on %s", type(event).__name__)

    def offer(self, event: LoopEvent) -> None:
        """Queue ``event`` without waiting; a full queue first drops its oldest motion frame, else its
        oldest event."""
        with self._ready:
            if self._stopping:
                return
            if len(self._events) >= self.maxsize:
                oldest_motion = next((e for e in self._events if isinstance(e, MotionFramed)), None)
                if oldest_motion is not None:
                    self._events.remove(oldest_motion)
                else:
                    self._events.popleft()
                self.dropped += 1
            self._events.append(event)
            self._ready.notify()

    def stop(self) -> None:
        """Deliver what is queued, then end the thread; returns at once, even if the callback is stuck."""
        with self._ready:
            self._stopping = True
            self._ready.notify()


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
            subscriber.stop()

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
            subscriber.stop()
        for subscriber in subscribers:
            subscriber.thread.join(timeout=5.0)
