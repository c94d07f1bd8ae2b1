"""Registration maths: a rigid transform between paired points with outlier rejection, and the scene frame
of a fitted resection-surface plane. numpy/scipy only, no I/O.

**Rigid transform (Kabsch/Umeyama without scale).** Given source points a_i and target points b_i, find the
rotation R and translation t minimising sum_i ||b_i - (R a_i + t)||^2. With the centroids a_bar, b_bar the
optimum is R = argmin sum ||(b_i - b_bar) - R (a_i - a_bar)||^2 (scipy's ``Rotation.align_vectors`` solves
exactly this Wahba problem) and t = b_bar - R a_bar.

**Outlier rejection (RANSAC + refit).** A marker detector sometimes returns a wrong position (a reflection,
another object of the marker's colour). Every 3-point subset (or ``max_subsets`` random ones) gives a
candidate transform; the one with the most points within ``inlier_threshold_m`` wins (ties: the smaller
inlier RMS). It is refitted on its inliers, and refit/re-classify repeats until the inlier set stops
changing. Residuals r_i = ||b_i - (R a_i + t)|| are reported for every point; RMS and max over the inliers.

**Scene frame of a plane.** A plane n . p + d = 0 in camera coordinates (unit n, d >= 0: the camera is on
the +n side) and a centre c on it give the scene frame: z_s = n (up, towards the camera), x_s = the unit
projection of a hint direction h onto the plane (by default the camera's +x, image right), y_s = z_s x x_s,
origin c. With R = [x_s y_s z_s] (columns, camera frame), ``camera_to_scene`` = [[R^T, -R^T c], [0, 1]].
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

CAMERA_X = np.array([1.0, 0.0, 0.0])
"""The camera's image-right axis (OpenCV frame): the default in-plane x hint of :func:`plane_frame`."""


@dataclass(frozen=True)
class RigidFitConfig:
    """Parameters of :func:`robust_rigid_transform`.

    Attributes:
        inlier_threshold_m: a pair is an inlier when its residual is at most this, metres.
        min_inliers: fewer inliers than this is a failed fit (ValueError).
        max_subsets: all 3-point subsets are tried when there are at most this many, else this many random ones.
        seed: seed of the random subsets.
    """

    inlier_threshold_m: float = 0.003
    min_inliers: int = 6
    max_subsets: int = 2000
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.inlier_threshold_m > 0:
            raise ValueError(f"inlier_threshold_m must be > 0, got {self.inlier_threshold_m}")
        if self.min_inliers < 3 or self.max_subsets < 1:
            raise ValueError(f"need min_inliers >= 3 and max_subsets >= 1, got {self.min_inliers}, {self.max_subsets}")


@dataclass(frozen=True, eq=False)
class RigidFit:
    """Result of :func:`robust_rigid_transform`.

    Attributes:
        transform: (4, 4) float64, source frame -> target frame.
        inliers: (n,) bool, the pairs the final fit used.
        residuals_m: (n,) float64, ||b_i - T a_i|| for every pair, metres.
        rms_m: root mean square residual over the inliers, metres.
        max_m: largest inlier residual, metres.
    """

    transform: np.ndarray
    inliers: np.ndarray
    residuals_m: np.ndarray
    rms_m: float
    max_m: float


def _check_pairs(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(source, dtype=np.float64), np.asarray(target, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape:
        raise ValueError(f"source and target must both have shape (n, 3), got {a.shape} and {b.shape}")
    if len(a) < 3:
        raise ValueError(f"need at least 3 point pairs, got {len(a)}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("source and target must be finite")
    return a, b


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """T p for (n, 3) points and a (4, 4) transform: (n, 3) float64."""
    points = np.asarray(points, dtype=np.float64)
    return points @ transform[:3, :3].T + transform[:3, 3]


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a_bar, b_bar = a.mean(axis=0), b.mean(axis=0)
    rotation, _ = Rotation.align_vectors(b - b_bar, a - a_bar)
    transform = np.eye(4)
    transform[:3, :3] = rotation.as_matrix()
    transform[:3, 3] = b_bar - transform[:3, :3] @ a_bar
    return transform


def rigid_transform(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The least-squares rigid transform T with target_i ~ T source_i (module docstring).

    Args:
        source, target: (n, 3) float, n >= 3 paired points, not all on one line; any units (metres here).

    Returns:
        (4, 4) float64, source frame -> target frame.
    """
    a, b = _check_pairs(source, target)
    if np.linalg.matrix_rank(a - a.mean(axis=0), tol=1e-9) < 2:
        raise ValueError("source points are collinear: the rotation about their line is undetermined")
    return _kabsch(a, b)


def residuals(transform: np.ndarray, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(n,) ||target_i - T source_i||, in the points' units."""
    return np.linalg.norm(np.asarray(target, dtype=np.float64) - transform_points(transform, source), axis=1)


def _subsets(n: int, config: RigidFitConfig) -> np.ndarray:
    count = n * (n - 1) * (n - 2) // 6
    if count <= config.max_subsets:
        return np.array(list(itertools.combinations(range(n), 3)))
    rng = np.random.default_rng(config.seed)
    return np.array([rng.choice(n, 3, replace=False) for _ in range(config.max_subsets)])


def robust_rigid_transform(source: np.ndarray, target: np.ndarray,
                           config: RigidFitConfig = RigidFitConfig()) -> RigidFit:
    """A rigid transform target ~ T source that ignores wrong pairs (RANSAC + refit, module docstring).

    Args:
        source, target: (n, 3) float, metres, paired points (n >= ``config.min_inliers``).
        config: inlier threshold, minimum inlier count, subsets.

    Returns:
        The fit with per-pair residuals.

    Raises:
        ValueError: bad shapes, or fewer than ``config.min_inliers`` pairs agree on one transform.
    """
    a, b = _check_pairs(source, target)
    best: tuple[int, float, np.ndarray] | None = None
    for subset in _subsets(len(a), config):
        if np.linalg.matrix_rank(a[subset] - a[subset].mean(axis=0), tol=1e-6) < 2:
            continue
        candidate = _kabsch(a[subset], b[subset])
        r = residuals(candidate, a, b)
        inside = r <= config.inlier_threshold_m
        score = (int(inside.sum()), float(np.sqrt(np.mean(r[inside] ** 2))) if inside.any() else np.inf)
        if best is None or score[0] > best[0] or (score[0] == best[0] and score[1] < best[1]):
            best = (*score, inside)
    if best is None or best[0] < config.min_inliers:
        found = 0 if best is None else best[0]
        raise ValueError(f"only {found} of {len(a)} point pairs agree on one rigid transform within "
                         f"{config.inlier_threshold_m * 1e3:g} mm (need {config.min_inliers})")
    inliers = best[2]
    for _ in range(20):
        transform = rigid_transform(a[inliers], b[inliers])
        r = residuals(transform, a, b)
        refit = r <= config.inlier_threshold_m
        if np.array_equal(refit, inliers) or refit.sum() < config.min_inliers:
            break
        inliers = refit
    r_in = r[inliers]
    return RigidFit(transform, inliers.copy(), r, float(np.sqrt(np.mean(r_in ** 2))), float(r_in.max()))


def _plane_axes(plane: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """(3, 3) columns x_s, y_s, z_s of the scene axes in the plane's frame (module docstring)."""
    normal = plane[:3] / np.linalg.norm(plane[:3])
    x = x_hint - (x_hint @ normal) * normal
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("x_hint is parallel to the plane's normal: the in-plane x axis is undetermined")
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(normal, x), normal])


def _oriented_plane(plane: np.ndarray) -> np.ndarray:
    plane = np.asarray(plane, dtype=np.float64)
    if plane.shape != (4,) or not np.all(np.isfinite(plane)) or np.linalg.norm(plane[:3]) < 1e-12:
        raise ValueError(f"plane must be a finite (4,) (a, b, c, d) with (a, b, c) != 0, got {plane}")
    plane = plane / np.linalg.norm(plane[:3])
    return plane if plane[3] >= 0 else -plane


def plane_frame(plane: np.ndarray, centre: np.ndarray, x_hint: np.ndarray = CAMERA_X) -> np.ndarray:
    """``camera_to_scene`` of the surface plane with its origin at ``centre`` (module docstring).

    Args:
        plane: (4,) (a, b, c, d) of a x + b y + c z + d = 0 in the camera frame (either sign).
        centre: (3,) metres, camera frame: the tissue's centre; it is projected onto the plane.
        x_hint: (3,) camera-frame direction whose projection onto the plane is the scene's +x.

    Returns:
        (4, 4) float64, camera frame -> scene frame; the plane is z = 0, the camera at z > 0.
    """
    plane = _oriented_plane(plane)
    centre = np.asarray(centre, dtype=np.float64)
    origin = centre - (plane[:3] @ centre + plane[3]) * plane[:3]
    axes = _plane_axes(plane, np.asarray(x_hint, dtype=np.float64))
    transform = np.eye(4)
    transform[:3, :3] = axes.T
    transform[:3, 3] = -axes.T @ origin
    return transform


def footprint_centre(points: np.ndarray, plane: np.ndarray, x_hint: np.ndarray = CAMERA_X) -> np.ndarray:
    """Centre of the tissue's footprint: the midpoint of the bounding box of ``points`` projected onto the
    plane, in the plane's (x_s, y_s) axes.

    The bounding box, not the centroid: a camera at an angle sees the tissue's top and one side, which pulls
    a centroid towards the camera; the box spans the footprint's edges either way.

    Args:
        points: (n, 3) tissue points, metres, camera frame, n >= 1.
        plane: (4,) the surface plane in the camera frame.
        x_hint: as for :func:`plane_frame`.

    Returns:
        (3,) float64, metres, camera frame, on the plane.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must have shape (n, 3) with n >= 1, got {points.shape}")
    plane = _oriented_plane(plane)
    provisional = plane_frame(plane, np.zeros(3), x_hint)
    in_plane = transform_points(provisional, points)[:, :2]
    middle = 0.5 * (in_plane.min(axis=0) + in_plane.max(axis=0))
    return transform_points(np.linalg.inv(provisional), np.array([[middle[0], middle[1], 0.0]]))[0]
