"""A recording behind the :class:`~bro_console.robot.driver.RobotDriver` protocol: the loop offline on a bag.

Step t observes frame t: every :meth:`RecordedDriver.observe` returns the current frame, and
:meth:`RecordedDriver.release` (which the loop calls once, at the end of every step) moves on to the next
one. Nothing moves: a recording cannot answer a retraction or be cut, so a retraction is accepted and
ignored, and an incision is reported as not performed (``performed_by="recording"``). The arm's joint
state is the PSM reading recorded with the frame observed last (:mod:`bro_console.robot.bag_psm`), if the
bag has one.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.robot.bag_psm import PsmReading
from bro_console.robot.driver import DriverFault, IncisionReport, JointState
from bro_console.robot.trajectory import RetractionTrajectory


class RecordedDriver:
    """Plays ``frames`` one per step (see the module docstring).

    Args:
        frames: the recorded frames in time order.
        psm: one PSM reading per frame, or None when the recording has none.
    """

    def __init__(self, frames: Sequence[RGBDFrame], psm: Sequence[PsmReading] | None = None) -> None:
        if len(frames) == 0:
            raise ValueError("frames must hold at least one frame")
        if psm is not None and len(psm) != len(frames):
            raise ValueError(f"psm must hold one reading per frame ({len(frames)}), got {len(psm)}")
        self.frames = frames
        self.psm = psm
        self.frame_index = 0
        self.observed_index: int | None = None
        self._stopped = threading.Event()

    def _check(self) -> None:
        if self._stopped.is_set():
            raise DriverFault("the recording is emergency-stopped")
        if self.frame_index >= len(self.frames):
            raise DriverFault(f"the recording has ended: all {len(self.frames)} frames have been observed")

    def observe(self) -> RGBDFrame:
        """The current step's frame."""
        self._check()
        self.observed_index = self.frame_index
        return self.frames[self.frame_index]

    def execute_retraction(self, trajectory: RetractionTrajectory) -> None:
        """Accepted and ignored: the recorded tissue moves as it was recorded."""
        if not isinstance(trajectory, RetractionTrajectory):
            raise ValueError(f"trajectory must be a RetractionTrajectory, got {type(trajectory).__name__}")
        self._check()

    def release(self) -> None:
        """End of the step: the next observation is the next frame."""
        self.frame_index += 1

    def execute_incision(self, points: np.ndarray) -> IncisionReport:
        """Reported as not performed: a recording cannot be cut."""
        self._check()
        return IncisionReport(np.asarray(points, dtype=np.float64), False, "recording",
                              "offline run on a recording: the incision was decided, not performed", 0.0)

    def stop(self) -> None:
        """Emergency stop: refuse every command until :meth:`clear_stop`."""
        self._stopped.set()

    def clear_stop(self) -> None:
        """Accept commands again after :meth:`stop`."""
        self._stopped.clear()

    def joint_state(self) -> JointState:
        """The recorded ``measured_js`` of the frame observed last (the loop records it after the step's
        release); jaw 0 when the bag has no jaw state.

        Raises:
            DriverFault: the recording has no joint state at or before that frame.
        """
        index = self.frame_index if self.observed_index is None else self.observed_index
        index = min(index, len(self.frames) - 1)
        reading = None if self.psm is None else self.psm[index]
        if reading is None or reading.joints is None or reading.joint_names is None:
            raise DriverFault("the recording has no PSM measured_js at or before this frame")
        jaw = 0.0 if reading.jaw_rad is None else reading.jaw_rad
        return JointState(reading.joint_names, reading.joints.copy(), jaw, reading.stamps_s["js"])
