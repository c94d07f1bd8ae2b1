"""What the controller feeds the read-only panels besides the view: the stage in progress, the latest
camera frame with the proposal projected, and the arm's readout.

Each feed keeps the newest value under its own lock; the controller's redraw and animation threads draw them.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

from bro_console.camera.frames import CameraIntrinsics, RGBDFrame
from bro_console.console.camera_image import PlanOverlay, camera_panel_images, plan_overlay
from bro_console.console.view_state import ConsoleView
from bro_console.console.wording import STATE_WORDS
from bro_console.loop.array_types import Image

RUNNING_STATES = {state: STATE_WORDS[state] for state in (
    "planning-path", "retracting", "observing", "classifying", "updating", "predicting", "incising", "releasing",
    "planning", "recording")}
"""Loop states that are work in progress, and how the status line names them."""


@dataclass(frozen=True)
class StageProgress:
    """The stage running: its name in words, when it started (monotonic s), and a fraction done if known."""

    label: str
    started_s: float
    fraction: float | None = None

    def elapsed_s(self) -> float:
        return time.monotonic() - self.started_s


class ProgressFeed:
    """Tracks the loop's stage from its state events (and a retraction's load steps)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._stage: StageProgress | None = None

    def on_state(self, state: str) -> None:
        """The loop announced ``state``: a running stage starts its clock, anything else ends it."""
        label = RUNNING_STATES.get(state)
        with self._lock:
            if label is None:
                self._stage = None
            elif self._stage is None or self._stage.label != label:
                self._stage = StageProgress(label, time.monotonic())

    def on_load_step(self, index: int, count: int) -> None:
        """Load step ``index`` of ``count`` of the retraction has settled (on the solver's thread; it may come
        before the loop's "retracting" event, which then keeps the fraction)."""
        label = RUNNING_STATES["retracting"]
        with self._lock:
            started = self._stage.started_s if self._stage is not None and self._stage.label == label else time.monotonic()
            self._stage = StageProgress(label, started, index / count)

    def current(self) -> StageProgress | None:
        with self._lock:
            return self._stage


class CameraFeed:
    """The latest camera frame and the image drawn from it (redrawn when the frame, the proposal on it or the
    tool tip's pixel changes)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()  # the newest frame and its count
        self._draw_lock = threading.Lock()  # one drawing at a time, from reading the frame to showing it
        self._frame: RGBDFrame | None = None
        self._frames = 0
        self._drawn_key: tuple[int, bytes | None, tuple[int, int] | None] | None = None

    def on_frame(self, frame: RGBDFrame) -> None:
        with self._lock:
            self._frame = frame
            self._frames += 1

    def draw_if_changed(self, view: ConsoleView | None,
                        tool_tip: Callable[[CameraIntrinsics], tuple[float, float] | None] | None,
                        show: Callable[[Image, Image, str], None]) -> bool:
        """Draw the newest frame for ``view``'s plan (q*, candidates, grasp, hinge, lifted outline; framed on
        its query grid): ``show(rgb, depth, caption)``, unless that frame with that plan and tool tip was the
        last shown. Returns whether it drew.

        Any thread may call it (the redraw and the animation threads both do): the drawings take turns, each
        reads the frame once its turn comes, so an older frame is never shown after a newer one; a drawing
        that raises is not remembered as shown.
        """
        with self._draw_lock:
            with self._lock:
                frame, count = self._frame, self._frames
            if frame is None:
                return False
            plan = None if view is None else plan_overlay(view)
            uv = None if tool_tip is None else tool_tip(frame.intrinsics)
            key = (count, None if plan is None else plan.key(), None if uv is None else (round(uv[0]), round(uv[1])))
            if key == self._drawn_key:
                return False
            region = None if view is None else view.query_points
            rgb, depth = camera_panel_images(frame, region=region, plan=plan, tool_tip_uv=uv)
            show(rgb, depth, camera_caption(count, frame.intrinsics, plan))
            self._drawn_key = key
            return True


def camera_caption(count: int, intrinsics: CameraIntrinsics, plan: PlanOverlay | None) -> str:
    """The camera panel's caption: which frame, that it is the camera's own view (turned as the camera stands),
    and what is drawn over it."""
    drawn = []
    if plan is not None:
        if plan.q_star is not None:
            drawn.append("gold q*")
        if plan.hinge is not None:
            drawn.append("blue lifted region")
        if plan.grasp is not None:
            drawn.append("green grasp")
        if len(plan.candidates):
            drawn.append("magenta cuts")
        if plan.missed_q_star is not None:
            drawn.append("orange cross: q* missed last time")
    k = intrinsics
    return (f"Frame {count} ({k.width} x {k.height}, cropped to the tissue), as the camera sees it "
            "(View: Camera view matches it)" + (": " + ", ".join(drawn) if drawn else "") + ".")
