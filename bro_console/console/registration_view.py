"""The console's view of the camera-arm registration (issue 15): the residuals of the calibration in use,
the session-start check of the tool-tip marker, and where the tool tip falls in the live camera image.

With no registration (the simulator, or an emulator run without ``--calibration``) the panel says so.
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


def registration_markdown(registration: Registration | None, start: StartCheck | None) -> str:
    """The Registration tab: calibration date, arm, camera, residuals (inliers), and the start check."""
    if registration is None:
        return ("No registration in use: the simulator knows its camera and arm placement. On a dVRK, "
                "`serve --calibration FILE` (from `bro-console calibrate`).")
    r = registration.residuals
    used = sum(r.inliers)
    lines = [f"**Calibrated** {registration.created} for **{registration.arm}**, camera "
             f"{registration.camera_serial or '(none recorded)'}.",
             f"Residuals over {used} of {len(r.inliers)} poses: **RMS {r.rms_mm:.2f} mm**, max {r.max_mm:.2f} mm."]
    if start is not None and start.check is not None:
        c = start.check
        verdict = "holds" if c.warning is None else "**does not hold**"
        distance = "marker not found" if c.distance_mm == float("inf") else f"{c.distance_mm:.1f} mm from prediction"
        lines.append(f"Session-start check: tool-tip marker {distance}; the registration {verdict}.")
    if start is not None and start.warning is not None:
        lines.append(f"**Warning:** {start.warning}")
    lines.append("In the camera image the cyan cross is where the registration puts the tool tip.")
    return "  \n".join(lines)
