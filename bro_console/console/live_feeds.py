"""What the controller feeds the read-only panels besides the view: the stage in progress, the latest
camera frame with the proposal projected, and the arm's readout.

Each feed keeps the newest value under its own lock; the controller's refresh thread draws them.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from bro_console.camera.frames import CameraIntrinsics, RGBDFrame
from bro_console.console.camera_image import camera_panel_images
from bro_console.console.view_state import ConsoleView

RUNNING_STATES = {"planning-path": "planning the arm's path", "retracting": "retracting the tissue",
                  "observing": "taking the camera frame", "classifying": "classifying the query points",
                  "updating": "updating the map (EM)", "predicting": "predicting the map",
                  "incising": "cutting", "releasing": "releasing the tissue", "planning": "choosing the next q*",
                  "recording": "recording the step"}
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
    """The latest camera frame and the image drawn from it (redrawn when the proposal on it changes)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._frame: RGBDFrame | None = None
        self._frames = 0
        self._drawn_key: tuple | None = None

    def on_frame(self, frame: RGBDFrame) -> None:
        with self._lock:
            self._frame = frame
            self._frames += 1

    def image_if_changed(self, view: ConsoleView | None, tool_tip: Callable[[CameraIntrinsics], tuple[float, float] | None]
                         | None = None) -> tuple[np.ndarray, np.ndarray, str] | None:
        """The camera panel's RGB and depth images and caption for ``view``'s q* and candidates (framed on
        its query grid), or None when nothing changed since the last call."""
        with self._lock:
            frame, count = self._frame, self._frames
        if frame is None:
            return None
        q_star = missed = None
        candidates = None
        if view is not None:
            if view.missed_q_star is not None:
                missed = view.query_points[view.missed_q_star]
            if view.acquisition_index is not None:
                q_star = view.query_points[view.acquisition_index]
            if len(view.incision_candidates):
                candidates = view.query_points[view.incision_candidates]
        uv = None if tool_tip is None else tool_tip(frame.intrinsics)
        key = (count, None if q_star is None else tuple(q_star), None if missed is None else tuple(missed),
               None if candidates is None else candidates.tobytes(), None if uv is None else (round(uv[0]), round(uv[1])))
        if key == self._drawn_key:
            return None
        self._drawn_key = key
        region = None if view is None else view.query_points
        rgb, depth = camera_panel_images(frame, region=region, q_star=q_star, candidates=candidates, tool_tip_uv=uv,
                                         missed_q_star=missed)
        k = frame.intrinsics
        caption = (f"Frame {count} ({k.width} x {k.height}, cropped to the tissue): q* gold ring, incision "
                   "candidates magenta"
                   + (", orange cross: the q* the last retraction did not expose" if missed is not None else "")
                   + ". Depth: blue near, red far, black no return.")
        return rgb, depth, caption
