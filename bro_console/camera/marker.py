"""The tool-tip marker: a coloured bead found in an RGB-D frame, its centre in the camera frame.

Why a bead and not an ArUco marker: a sphere looks the same from every direction, so its centre is a
fixed point of the tool whatever the wrist does, and the depth image alone locates it (an ArUco pose needs
the tag flat and well lit, and on a D405 at 20-30 cm a 1 cm tag is 40 pixels across). The bead is a
matt, saturated green (nothing in the surgical scene is green), about 1 cm across, held in the closed jaws
at the tool tip.

Detection: (1) pixels whose colour is bead-green (g > ``ratio`` r and g > ``ratio`` b and g >= ``min_green``);
(2) the largest 8-connected blob of them; (3) its pixels with depth, back-projected by
:func:`~bro_console.camera.frames.depth_to_cloud` (the one back-projection of the package) in the camera
frame; (4) the sphere of the known radius r through them: c = argmin sum_i (||p_i - c|| - r)^2 (scipy
``least_squares``), started at the blob's centroid pushed r further along the viewing ray (the camera sees
the near cap, whose points lie in front of the centre).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage
from scipy.optimize import least_squares

from bro_console.camera.frames import RGBDFrame, depth_to_cloud

BEAD_RGB = (40, 200, 60)
"""The bead's colour as the simulator renders it (the detector only needs it green)."""


@dataclass(frozen=True)
class BeadConfig:
    """The bead and how it is found.

    Attributes:
        radius_m: the bead's radius, metres.
        ratio: a bead pixel's green exceeds red and blue by this factor.
        min_green: a bead pixel's green is at least this (0-255).
        min_pixels: fewer bead pixels with depth than this: not detected.
    """

    radius_m: float = 0.005
    ratio: float = 1.5
    min_green: int = 60
    min_pixels: int = 8

    def __post_init__(self) -> None:
        if not (self.radius_m > 0 and self.ratio > 1 and self.min_pixels >= 4):
            raise ValueError(f"need radius_m > 0, ratio > 1 and min_pixels >= 4, got {self}")


@dataclass(frozen=True, eq=False)
class BeadDetection:
    """A bead found in one frame.

    Attributes:
        centre: (3,) float64, the sphere's centre, metres, camera frame (OpenCV).
        pixel: (2,) float64, the blob's centroid (u, v) in pixels.
        n_points: bead pixels with depth used by the sphere fit.
        fit_rms_m: RMS of ||p_i - c|| - r over those points, metres.
    """

    centre: np.ndarray
    pixel: np.ndarray
    n_points: int
    fit_rms_m: float


def bead_mask(color: np.ndarray, config: BeadConfig = BeadConfig()) -> np.ndarray:
    """(H, W) bool: the pixels of the largest bead-coloured blob of an (H, W, 3) uint8 RGB image."""
    rgb = np.asarray(color).astype(np.int32)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    green = (g > config.ratio * r) & (g > config.ratio * b) & (g >= config.min_green)
    labels, count = ndimage.label(green, structure=np.ones((3, 3)))
    if count == 0:
        return green
    sizes = np.bincount(labels.ravel())[1:]
    return labels == 1 + int(np.argmax(sizes))


def fit_sphere(points: np.ndarray, radius_m: float, start: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre of the sphere of radius ``radius_m`` nearest to ``points`` ((n, 3), metres) and the RMS of
    ||p_i - c|| - r, starting the search at ``start`` (3,)."""
    result = least_squares(lambda c: np.linalg.norm(points - c, axis=1) - radius_m, start, method="lm")
    return result.x, float(np.sqrt(np.mean(result.fun ** 2)))


def detect_bead(frame: RGBDFrame, config: BeadConfig = BeadConfig()) -> BeadDetection | None:
    """The bead in ``frame`` (module docstring), or None when too few bead pixels have depth."""
    mask = bead_mask(frame.color, config)
    masked = replace(frame, depth_m=np.where(mask, frame.depth_m, 0.0).astype(np.float32),
                     camera_to_scene=np.eye(4))
    points, _ = depth_to_cloud(masked, min_depth_m=1e-6, max_depth_m=np.inf)
    if len(points) < config.min_pixels:
        return None
    centroid = points.mean(axis=0)
    centre, rms = fit_sphere(points, config.radius_m, centroid * (1.0 + config.radius_m / np.linalg.norm(centroid)))
    v, u = np.nonzero(mask)
    return BeadDetection(centre, np.array([u.mean(), v.mean()]), len(points), rms)
