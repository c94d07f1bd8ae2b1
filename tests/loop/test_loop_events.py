"""The loop's event bus: publishing never waits for a subscriber, a subscriber that falls behind loses motion
frames before anything else, and closing never hangs on a stuck subscriber."""

from __future__ import annotations

import threading
import time

import numpy as np
from waits import wait_until

from bro_console.loop.arm_drawing import MotionPicture
from bro_console.loop.events import EventBus, Faulted, MotionFramed, StateChanged


def _motion(k: int) -> MotionFramed:
    return MotionFramed(0, MotionPicture(np.zeros((3, 3)), None, k, 100))


def _held_subscriber(bus: EventBus):
    """A subscriber stuck in its first callback (on a "first" event published here) until ``release`` is
    set, so that what is published next queues; returns (heard, release)."""
    heard, entered, release = [], threading.Event(), threading.Event()

    def callback(event) -> None:
        entered.set()
        assert release.wait(30)
        heard.append(event)

    bus.subscribe(callback)
    bus.publish(StateChanged(0, "first"))
    assert entered.wait(30)
    return heard, release


def test_a_subscriber_that_falls_behind_loses_motion_frames_first_and_keeps_every_other_event():
    bus = EventBus(maxsize=8)
    heard, release = _held_subscriber(bus)
    kept = [StateChanged(0, "observing"), Faulted(0, "x"), StateChanged(0, "classifying")]
    started = time.monotonic()
    bus.publish(kept[0])
    for k in range(50):
        bus.publish(_motion(k))
    bus.publish(kept[1])
    for k in range(50, 60):
        bus.publish(_motion(k))
    bus.publish(kept[2])
    assert time.monotonic() - started < 5.0  # 63 publishes never waited for the stuck subscriber
    release.set()
    wait_until(lambda: len(heard) == 1 + 8, what="the queued events")
    assert [e for e in heard[1:] if not isinstance(e, MotionFramed)] == kept  # every other event, in order
    motion = [e.picture.load_step for e in heard if isinstance(e, MotionFramed)]
    assert motion == list(range(55, 60))  # the newest five: the queue held 8, three of them the other events
    assert heard[-1] is kept[2]
    bus.close()


def test_a_full_queue_without_motion_frames_drops_its_oldest_event():
    bus = EventBus(maxsize=3)
    heard, release = _held_subscriber(bus)
    events = [StateChanged(0, f"s{k}") for k in range(5)]
    for event in events:
        bus.publish(event)
    release.set()
    wait_until(lambda: len(heard) == 4, what="the queued events")
    assert heard[1:] == events[2:]
    bus.close()


def test_close_returns_with_a_subscriber_stuck_on_a_full_queue():
    bus = EventBus(maxsize=2)
    heard, release = _held_subscriber(bus)
    for k in range(10):
        bus.publish(_motion(k))
    closing = threading.Thread(target=bus.close)
    closing.start()
    closing.join(30)
    assert not closing.is_alive()  # it waited its join timeout, not forever
    bus.publish(StateChanged(0, "after close"))  # nobody hears it; publishing still returns
    release.set()
    wait_until(lambda: len(heard) == 3, what="what was queued before the close")
    assert [e.picture.load_step for e in heard[1:]] == [8, 9]


def test_a_subscriber_that_raises_keeps_hearing_later_events(caplog):
    bus, heard = EventBus(), []

    def callback(event) -> None:
        if isinstance(event, Faulted):
            raise RuntimeError("broken subscriber")
        heard.append(event)

    bus.subscribe(callback)
    events = [StateChanged(0, "a"), Faulted(0, "boom"), StateChanged(0, "b")]
    for event in events:
        bus.publish(event)
    wait_until(lambda: len(heard) == 2, what="the events after the failure")
    assert heard == [events[0], events[2]]
    assert "loop event subscriber failed on Faulted" in caplog.text
    bus.close()
