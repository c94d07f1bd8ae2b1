"""The registration checked against the arm in use: the session-start check of the tool-tip marker and
where the tool tip falls in the live camera image (issue 15), read from a dVRK driver (moves nothing).
"""

from __future__ import annotations

from dataclasses import dataclass

from bro_console.camera.frames import CameraIntrinsics
from bro_console.camera.marker import detect_bead
from bro_console.registration.calibration import Registration
from bro_console.registration.checks import TipCheck, project_tool_tip, tip_check
from bro_console.robot.dvrk import DvrkDriver


@dataclass(frozen=True)
class StartCheck:
    """The session-start check: its result, or why it could not run."""

    check: TipCheck | None
    note: str | None = None

    @property
    def warning(self) -> str | None:
        """A sentence for the operator when the registration no longer holds (or could not be checked)."""
        if self.check is not None:
            return self.check.warning
        return self.note


def start_check(registration: Registration, driver: object) -> StartCheck:
    """Re-detect the tool-tip marker where the arm stands now (the home pose at session start) and compare
    it with the calibration's prediction (:func:`~bro_console.registration.checks.tip_check`). Moves
    nothing; a driver without ``measured_cp`` or a failing read gives a note instead."""
    if not isinstance(driver, DvrkDriver):
        return StartCheck(None, None)
    try:
        pose = driver.measured_cp()
        frame = driver.observe()
    except Exception as error:  # no pose or no frame: say so, do not guess
        return StartCheck(None, f"registration check not run: {error}")
    detection = detect_bead(frame)
    return StartCheck(tip_check(registration, None if detection is None else detection.centre, pose))


def tool_tip_pixel(registration: Registration | None, driver: object,
                   intrinsics: CameraIntrinsics) -> tuple[float, float] | None:
    """(u, v) of the tool-tip marker predicted by the registration from the arm's measured pose, or None
    (no registration, no dVRK driver, no fresh pose, behind the camera)."""
    if registration is None or not isinstance(driver, DvrkDriver):
        return None
    try:
        return project_tool_tip(registration, driver.measured_cp(), intrinsics)
    except Exception:  # a stale pose: draw nothing rather than an old tip
        return None
