"""What the console shows of a registration and checks at session start (pure functions).

- :func:`tip_check`: at the home pose, the marker is detected afresh and compared with where the
  calibration predicts it, b_hat = T_camera<-arm P m (P the ``measured_cp``, m the marker offset); the
  distance ||b - b_hat|| over ``warn_mm`` (default 3 mm) gives a warning: the camera or the arm's base has
  moved since calibration.
- :func:`project_tool_tip`: the tool tip in the camera image, (u, v) = (f_x x / z + c_x, f_y y / z + c_y)
  of p = T_camera<-arm P m, for drawing on the live image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.camera.frames import CameraIntrinsics
from bro_console.registration.calibration import Registration

WARN_MM = 3.0
"""Default distance between the detected and predicted marker above which the session start warns."""


@dataclass(frozen=True)
class TipCheck:
    """Result of :func:`tip_check`.

    Attributes:
        distance_mm: ||detected - predicted||, mm.
        predicted: (3,) float64, where the calibration puts the marker, metres, camera frame.
        warning: a sentence for the operator when ``distance_mm`` > the threshold, else None.
    """

    distance_mm: float
    predicted: np.ndarray
    warning: str | None


def predicted_marker(registration: Registration, tip_pose: np.ndarray) -> np.ndarray:
    """(3,) the marker's centre in the camera frame, metres, for ``tip_pose`` ((4, 4) measured_cp, arm frame)."""
    offset = np.append(registration.inputs.marker_offset, 1.0)
    return (registration.camera_from_arm @ np.asarray(tip_pose, dtype=np.float64) @ offset)[:3]


def tip_check(registration: Registration, detected: np.ndarray | None, tip_pose: np.ndarray,
              warn_mm: float = WARN_MM) -> TipCheck:
    """Compare a fresh detection of the marker with the calibration's prediction (module docstring).

    Args:
        registration: the calibration in use.
        detected: (3,) the detected marker centre, metres, camera frame (``BeadDetection.centre``), or None
            when the marker was not found (a warning, distance inf).
        tip_pose: (4, 4) the arm's ``measured_cp`` at the same moment, arm base frame.
        warn_mm: warning threshold, mm.
    """
    predicted = predicted_marker(registration, tip_pose)
    if detected is None:
        return TipCheck(float("inf"), predicted, "registration check: the tool-tip marker is not visible at the "
                                                 "home pose; the registration cannot be confirmed")
    distance_mm = float(np.linalg.norm(np.asarray(detected, dtype=np.float64) - predicted) * 1e3)
    warning = None
    if distance_mm > warn_mm:
        warning = (f"registration check: the tool tip is {distance_mm:.1f} mm from where the calibration of "
                   f"{registration.created} predicts (limit {warn_mm:g} mm); the camera or the arm has moved: "
                   f"calibrate again before moving the arm")
    return TipCheck(distance_mm, predicted, warning)


def project_tool_tip(registration: Registration, tip_pose: np.ndarray,
                     intrinsics: CameraIntrinsics) -> tuple[float, float] | None:
    """Pixel (u, v) of the marker at ``tip_pose`` ((4, 4) measured_cp, arm frame) in the camera image, or
    None when it is behind the camera. May lie outside the image (the caller clips)."""
    u, v = intrinsics.project(predicted_marker(registration, tip_pose)[None])[0]
    return None if np.isnan(u) else (float(u), float(v))
