"""The console's view of the camera-arm registration (issue 15): the residuals of the calibration in use
and the session-start check of the tool-tip marker (:mod:`bro_console.registration.session_check` runs it
on the arm; the loop side passes its result and the tool tip's pixel through the loop port).

With no registration (the simulator, or an emulator run without ``--calibration``) the panel says so.
"""

from __future__ import annotations

from bro_console.registration.calibration import Registration
from bro_console.registration.session_check import StartCheck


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
