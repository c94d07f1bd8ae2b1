"""Weight-free tissue segmentation of a real cloud: drop the dominant plane, keep the largest cluster.

The paper segmented the tissue with Segment Anything, whose weights are not available here. A tissue
sample lying on the resection surface is, geometrically, a blob on a plane, so: (1) fit the dominant
plane by RANSAC (open3d ``segment_plane``) and remove its inliers (the surface, within
``plane_distance_m``); (2) cluster what is left by DBSCAN (open3d ``cluster_dbscan``) and keep the largest
cluster (the tissue) together with every cluster at least ``min_cluster_fraction`` of its size, dropping
instruments' stray points, speckle and outliers. A retracted tissue is often two clusters: the camera
does not see the fold, so the lifted half and the half at rest are apart by more than ``cluster_eps_m``
(measured: a half-plane retraction of a 8 cm BOX gave clusters of 604 and 335 points). Cost: DBSCAN is the
dominant term; subsample a full-resolution frame (``depth_to_cloud(..., stride=2)``) for speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SegmentationConfig:
    """Parameters of :func:`segment_tissue`.

    Attributes:
        plane_distance_m: RANSAC inlier distance: points closer to the plane are surface, metres.
        ransac_iterations: RANSAC iterations of the plane fit.
        cluster_eps_m: DBSCAN neighbourhood radius, metres (about 2-3 point spacings).
        cluster_min_points: DBSCAN core-point neighbour count.
        min_cluster_fraction: a cluster is tissue when it has at least this fraction of the largest
            cluster's points (1.0: the largest cluster only).
        seed: seed of open3d's RANSAC sampling (with the least-squares refit, results are reproducible).
    """

    plane_distance_m: float = 0.004
    ransac_iterations: int = 1000
    cluster_eps_m: float = 0.006
    cluster_min_points: int = 10
    min_cluster_fraction: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.min_cluster_fraction <= 1.0:
            raise ValueError(f"SegmentationConfig.min_cluster_fraction must be in (0, 1], got {self.min_cluster_fraction}")
        for name in ("plane_distance_m", "cluster_eps_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SegmentationConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("ransac_iterations", "cluster_min_points"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"SegmentationConfig.{name} must be an int >= 1, got {getattr(self, name)}")


@dataclass(frozen=True, eq=False)
class TissueSegmentation:
    """Result of :func:`segment_tissue`.

    Attributes:
        mask: (n,) bool over the input points: True for the tissue (the large clusters off the plane).
        points: (k, 3) float64, the tissue points (``input[mask]``), same frame and units as the input.
        colors: (k, 3) uint8 of those points, or None if no colours were given.
        plane: (4,) float64 (a, b, c, d) of the removed plane a x + b y + c z + d = 0, unit (a, b, c),
            d >= 0 (least-squares refit on the RANSAC inliers).
        n_plane_inliers: points removed as the plane.
        n_clusters: DBSCAN clusters found off the plane (0: nothing but plane and noise; mask all False).
    """

    mask: np.ndarray
    points: np.ndarray
    colors: np.ndarray | None
    plane: np.ndarray
    n_plane_inliers: int
    n_clusters: int


def _refine_plane(
    points: np.ndarray, plane: np.ndarray, distance_m: float, rounds: int = 5
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares refit of a RANSAC plane on its inliers until the inlier set stops changing.

    open3d runs RANSAC on several threads, so its plane varies slightly from run to run even with a
    fixed seed; the refit converges to the same plane and inlier set from any of them.
    Returns the plane (a, b, c, d) with unit normal, signed so that d >= 0 (the frame's origin, i.e. the
    camera for a camera-frame cloud, is on the positive side), and the (n,) inlier mask.
    """
    plane = plane / np.linalg.norm(plane[:3])
    inliers = np.abs(points @ plane[:3] + plane[3]) <= distance_m
    for _ in range(rounds):
        if inliers.sum() < 3:
            break
        centroid = points[inliers].mean(axis=0)
        normal = np.linalg.svd(points[inliers] - centroid, full_matrices=False)[2][-1]
        normal = normal if normal @ plane[:3] >= 0 else -normal
        plane = np.append(normal, -normal @ centroid)
        refit = np.abs(points @ normal + plane[3]) <= distance_m
        if np.array_equal(refit, inliers):
            break
        inliers = refit
    return (plane if plane[3] >= 0 else -plane), inliers


def segment_tissue(
    points: np.ndarray, colors: np.ndarray | None = None, config: SegmentationConfig = SegmentationConfig()
) -> TissueSegmentation:
    """Segment the tissue from a cloud of it lying on the resection surface.

    Args:
        points: (n, 3) float, metres, any frame (camera or scene); n >= 3.
        colors: (n, 3) uint8 RGB of the points, or None.
        config: plane and cluster parameters.

    Returns:
        The tissue mask and points, the removed plane, and counts.
    """
    import open3d as o3d

    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind not in "fiu":
        raise ValueError(f"points must be a numeric (n, 3) array, got {points.dtype} {points.shape}")
    if len(points) < 3:
        raise ValueError(f"points must hold at least 3 points to fit a plane, got {len(points)}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points must be finite")
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise ValueError(f"colors must be uint8 of shape {points.shape}, got {colors.dtype} {colors.shape}")
    o3d.utility.random.seed(config.seed)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    plane, inliers = cloud.segment_plane(config.plane_distance_m, 3, config.ransac_iterations)
    plane, on_plane = _refine_plane(points.astype(np.float64), np.asarray(plane, np.float64),
                                    config.plane_distance_m)
    off_plane = ~on_plane
    mask = np.zeros(len(points), bool)
    n_clusters = 0
    remaining = np.flatnonzero(off_plane)
    if len(remaining):
        labels = np.asarray(
            cloud.select_by_index(remaining.tolist()).cluster_dbscan(config.cluster_eps_m, config.cluster_min_points)
        )
        n_clusters = int(labels.max()) + 1 if len(labels) else 0
        if n_clusters:
            sizes = np.bincount(labels[labels >= 0])
            kept = np.flatnonzero(sizes >= config.min_cluster_fraction * sizes.max())
            mask[remaining[np.isin(labels, kept)]] = True
    return TissueSegmentation(
        mask=mask, points=points[mask].astype(np.float64), colors=None if colors is None else colors[mask],
        plane=plane, n_plane_inliers=int(on_plane.sum()), n_clusters=n_clusters,
    )
