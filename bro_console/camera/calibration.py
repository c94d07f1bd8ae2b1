"""The fixed camera -> scene extrinsic calibration, loaded from a file and checked to be rigid.

A calibration file is either a ``.npy`` holding the 4x4 matrix, or JSON holding the matrix as a list of
4 rows or as ``{"camera_to_scene": [[...], ...]}``. The matrix takes OpenCV camera-frame points (metres)
to the scene frame, whose z = 0 plane is the resection surface (see :mod:`bro_console.camera.frames`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bro_console.untrusted import read_json, read_npy

_MAX_BYTES = 2**20
"""Largest calibration file read (a 4x4 matrix is about 200 bytes of JSON)."""


def check_rigid_transform(matrix: np.ndarray, name: str = "camera_to_scene", *, atol: float = 1e-6) -> np.ndarray:
    """``matrix`` as a (4, 4) float64 rigid transform; ValueError naming ``name`` if it is not one.

    Rigid: finite, last row (0, 0, 0, 1), rotation block R with R^T R = I and det R = +1 (within atol).
    """
    array = np.asarray(matrix, dtype=np.float64)
    if array.shape != (4, 4) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be a finite 4x4 matrix, got shape {array.shape}")
    if not np.allclose(array[3], [0.0, 0.0, 0.0, 1.0], atol=atol):
        raise ValueError(f"{name} must have last row (0, 0, 0, 1), got {array[3].tolist()}")
    rotation = array[:3, :3]
    if not np.allclose(rotation.T @ rotation, np.eye(3), atol=atol) or np.linalg.det(rotation) < 0:
        raise ValueError(f"{name} rotation block must be a proper rotation (orthonormal, det +1)")
    return array


def load_camera_to_scene(path: str | Path) -> np.ndarray:
    """Read a calibration file (``.npy`` or JSON, see the module docstring) -> (4, 4) float64.

    The file is untrusted: size, JSON depth and the ``.npy`` header are checked before it is parsed;
    ValueError (one line naming the file) for anything that is not a rigid 4x4 transform."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file {path} does not exist")
    try:
        if path.suffix == ".npy":
            matrix = read_npy(path, max_bytes=_MAX_BYTES)
        else:
            content = read_json(path, max_bytes=_MAX_BYTES)
            matrix = content["camera_to_scene"] if isinstance(content, dict) else content
    except (ValueError, KeyError, OSError) as error:
        raise ValueError(f"calibration file {path} is not a 4x4 .npy or JSON calibration: {error!r}") from None
    try:
        return check_rigid_transform(matrix, f"camera_to_scene in {path}")
    except (TypeError, OverflowError) as error:  # e.g. rows of strings or of objects
        raise ValueError(f"camera_to_scene in {path} must be a finite 4x4 matrix: {error}") from None
