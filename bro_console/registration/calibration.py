"""The calibration file: ``camera_to_scene``, ``scene_from_arm``, their residuals and the raw inputs they
were solved from, so that a calibration can be re-solved (:func:`solve_registration`) and audited.

Solving (maths in :mod:`bro_console.core.registration`):

1. the surface plane n . p + d = 0 (camera frame) and the tissue's footprint centre c give
   ``camera_to_scene`` = :func:`~bro_console.core.registration.plane_frame` (plane, c);
2. the marker's position in the arm frame for pose i is a_i = P_i m (P_i the (4, 4) ``measured_cp``,
   m the marker's offset in the tool-tip frame); its detection b_i is in the camera frame. The robust
   rigid fit b_i ~ T a_i gives ``camera_from_arm`` = T, and ``scene_from_arm`` = ``camera_to_scene`` T.

File: JSON, ``schema_version`` :data:`SCHEMA_VERSION`; matrices as lists of 4 rows, lengths in metres
except the residuals (mm, for people). A missed detection is ``null``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from bro_console.camera.calibration import check_rigid_transform
from bro_console.core.registration import RigidFitConfig, plane_frame, robust_rigid_transform
from bro_console.untrusted import read_json

SCHEMA_VERSION = 1
MAX_FILE_BYTES = 4 * 2**20
"""Largest calibration file read (a registration of 12 poses is about 10 kB); checked before it is parsed."""
KIND = "bro-console registration"


class CalibrationError(ValueError):
    """A calibration that must not be used: a malformed file, or a solve whose residuals are too large."""


@dataclass(frozen=True)
class SolveConfig:
    """How :func:`solve_registration` solves and what it accepts.

    Attributes:
        inlier_threshold_m: a detection farther than this from the fitted marker position is a wrong one.
        min_inliers: fewer agreeing detections than this: no calibration.
        max_rms_m: refuse a calibration whose inlier RMS residual exceeds this (default 2 mm).
    """

    inlier_threshold_m: float = 0.003
    min_inliers: int = 6
    max_rms_m: float = 0.002

    def __post_init__(self) -> None:
        if not (self.inlier_threshold_m > 0 and self.max_rms_m > 0):
            raise ValueError(f"inlier_threshold_m and max_rms_m must be > 0, got {self.inlier_threshold_m}, "
                             f"{self.max_rms_m}")


@dataclass(frozen=True, eq=False)
class RegistrationInputs:
    """What was measured: everything a calibration is solved from.

    Attributes:
        plane: (4,) float64 (a, b, c, d), the surface plane a x + b y + c z + d = 0 in the camera frame (metres).
        tissue_centre: (3,) float64, metres, camera frame: the tissue footprint's centre (the scene origin).
        tip_poses: (n, 4, 4) float64, ``measured_cp`` of each pose, arm base frame, metres.
        detections: (n, 3) float64, the marker's centre per pose, metres, camera frame; NaN rows: not detected.
        marker_offset: (3,) float64, the marker's centre in the tool-tip frame, metres.
    """

    plane: np.ndarray
    tissue_centre: np.ndarray
    tip_poses: np.ndarray
    detections: np.ndarray
    marker_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        n = len(self.tip_poses)
        shapes = {"plane": (4,), "tissue_centre": (3,), "tip_poses": (n, 4, 4), "detections": (n, 3),
                  "marker_offset": (3,)}
        for name, shape in shapes.items():
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {np.shape(getattr(self, name))}")

    def marker_in_arm(self) -> np.ndarray:
        """(n, 3) a_i = P_i m, the marker's centre per pose, metres, arm base frame."""
        offset = np.append(self.marker_offset, 1.0)
        return (self.tip_poses @ offset)[:, :3]


@dataclass(frozen=True)
class Residuals:
    """How well the marker detections agree with the solved transform (mm).

    Attributes:
        rms_mm, max_mm: over the inliers.
        per_point_mm: one per pose, ||b_i - T a_i|| (None where the marker was not detected).
        inliers: one per pose, used by the final fit.
    """

    rms_mm: float
    max_mm: float
    per_point_mm: tuple[float | None, ...]
    inliers: tuple[bool, ...]


@dataclass(frozen=True, eq=False)
class Registration:
    """One calibration: where the camera and the arm are in the scene frame, and how well that is known.

    Attributes:
        camera_to_scene: (4, 4) float64, camera frame (OpenCV) -> scene frame (surface z = 0).
        scene_from_arm: (4, 4) float64, the arm's CRTK base frame (of measured_cp) -> scene frame.
        arm: dVRK arm namespace, e.g. "PSM1".
        camera_serial: the camera's serial number, or None (simulated, recorded).
        created: ISO 8601 UTC time of the measurement.
        residuals: per-pose residuals of the marker fit.
        inputs: the raw measurements (:func:`solve_registration` re-solves from them).
        config: how it was solved.
    """

    camera_to_scene: np.ndarray
    scene_from_arm: np.ndarray
    arm: str
    camera_serial: str | None
    created: str
    residuals: Residuals
    inputs: RegistrationInputs
    config: SolveConfig = SolveConfig()

    @property
    def camera_from_arm(self) -> np.ndarray:
        """(4, 4) arm base frame -> camera frame."""
        return np.linalg.inv(self.camera_to_scene) @ self.scene_from_arm


def solve_registration(inputs: RegistrationInputs, *, arm: str, camera_serial: str | None,
                       config: SolveConfig = SolveConfig(), created: str | None = None) -> Registration:
    """Solve ``camera_to_scene`` and ``scene_from_arm`` from ``inputs`` (module docstring).

    Raises:
        CalibrationError: too few detections agree, or the inlier RMS exceeds ``config.max_rms_m``; the
            message gives the residuals and what to do.
    """
    camera_to_scene = plane_frame(inputs.plane, inputs.tissue_centre)
    seen = np.all(np.isfinite(inputs.detections), axis=1)
    if seen.sum() < config.min_inliers:
        raise CalibrationError(f"the marker was detected in {seen.sum()} of {len(seen)} poses; need at least "
                               f"{config.min_inliers} (is the marker in view and unoccluded?)")
    try:
        fit = robust_rigid_transform(inputs.marker_in_arm()[seen], inputs.detections[seen],
                                     RigidFitConfig(config.inlier_threshold_m, config.min_inliers))
    except ValueError as error:
        raise CalibrationError(f"no consistent arm -> camera transform: {error}") from error
    per_point: list[float | None] = [None] * len(seen)
    inliers = [False] * len(seen)
    for k, i in enumerate(np.flatnonzero(seen)):
        per_point[i], inliers[i] = float(fit.residuals_m[k] * 1e3), bool(fit.inliers[k])
    residuals = Residuals(fit.rms_m * 1e3, fit.max_m * 1e3, tuple(per_point), tuple(inliers))
    if fit.rms_m > config.max_rms_m:
        raise CalibrationError(
            f"registration RMS {residuals.rms_mm:.2f} mm (max {residuals.max_mm:.2f} mm over {sum(inliers)} "
            f"inliers) exceeds the {config.max_rms_m * 1e3:g} mm threshold; not written. Check the marker is "
            f"fixed at the tool tip and the camera is steady, then calibrate again")
    created = created or datetime.now(timezone.utc).isoformat(timespec="seconds")
    return Registration(camera_to_scene, camera_to_scene @ fit.transform, arm, camera_serial, created,
                        residuals, inputs, config)


def _rows(matrix: np.ndarray) -> list:
    return np.asarray(matrix, dtype=np.float64).tolist()


def registration_json(registration: Registration) -> dict[str, Any]:
    """The JSON object of a calibration file."""
    r, i, c = registration.residuals, registration.inputs, registration.config
    detections = [None if not np.all(np.isfinite(d)) else d.tolist() for d in i.detections]
    return {
        "schema_version": SCHEMA_VERSION, "kind": KIND, "created": registration.created,
        "arm": registration.arm, "camera_serial": registration.camera_serial,
        "camera_to_scene": _rows(registration.camera_to_scene), "scene_from_arm": _rows(registration.scene_from_arm),
        "residuals": {"rms_mm": r.rms_mm, "max_mm": r.max_mm, "per_point_mm": list(r.per_point_mm),
                      "inliers": list(r.inliers)},
        "solve": {"inlier_threshold_m": c.inlier_threshold_m, "min_inliers": c.min_inliers, "max_rms_m": c.max_rms_m},
        "inputs": {"plane_camera": i.plane.tolist(), "tissue_centre_camera_m": i.tissue_centre.tolist(),
                   "marker_offset_tool_m": i.marker_offset.tolist(),
                   "tip_poses_arm": [_rows(p) for p in i.tip_poses], "detections_camera_m": detections},
    }


def save_registration(registration: Registration, path: str | Path) -> None:
    """Write ``registration`` to ``path`` as JSON (module docstring)."""
    Path(path).write_text(json.dumps(registration_json(registration), indent=1) + "\n")


def is_registration_file(content: Any) -> bool:
    """True if parsed JSON ``content`` is a calibration file of this module (it has a schema version)."""
    return isinstance(content, dict) and "schema_version" in content


def load_registration(path: str | Path) -> Registration:
    """Read a calibration file; CalibrationError naming the file and the field if it is not a valid one."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file {path} does not exist")
    try:
        content = read_json(path, max_bytes=MAX_FILE_BYTES)
    except ValueError as error:  # the message names the file: too large, too deep, not JSON
        raise CalibrationError(f"calibration file {error}") from None
    if not is_registration_file(content):
        raise CalibrationError(f"{path} is not a registration file (no schema_version); make one with "
                               f"bro-console calibrate")
    if content["schema_version"] != SCHEMA_VERSION:
        raise CalibrationError(f"{path} has schema_version {content['schema_version']!r}; this version reads "
                               f"{SCHEMA_VERSION}")
    try:
        i, r, s = content["inputs"], content["residuals"], content["solve"]
        detections = np.array([[np.nan] * 3 if d is None else d for d in i["detections_camera_m"]], dtype=np.float64)
        inputs = RegistrationInputs(np.array(i["plane_camera"], float), np.array(i["tissue_centre_camera_m"], float),
                                    np.array(i["tip_poses_arm"], float).reshape(-1, 4, 4), detections.reshape(-1, 3),
                                    np.array(i["marker_offset_tool_m"], float))
        return Registration(
            check_rigid_transform(content["camera_to_scene"], f"camera_to_scene in {path}"),
            check_rigid_transform(content["scene_from_arm"], f"scene_from_arm in {path}"),
            str(content["arm"]), content["camera_serial"], str(content["created"]),
            Residuals(float(r["rms_mm"]), float(r["max_mm"]), tuple(r["per_point_mm"]), tuple(r["inliers"])),
            inputs, SolveConfig(float(s["inlier_threshold_m"]), int(s["min_inliers"]), float(s["max_rms_m"])))
    except (KeyError, TypeError, ValueError, IndexError, OverflowError, AttributeError) as error:
        raise CalibrationError(f"calibration file {path} is malformed: {error!r}") from None
