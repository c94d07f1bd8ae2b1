"""segment_tissue on a synthetic cloud: a tilted plane, a tissue bump, a small second blob and outliers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bro_console.camera.segmentation import SegmentationConfig, segment_tissue


def synthetic_cloud(seed: int = 0):
    """Points (n, 3) in a tilted frame, with a label per point: 0 plane, 1 bump, 2 small blob, 3 outlier.

    Plane: 20 x 20 cm at 2 mm spacing (a D405 at 25 cm, every 3rd pixel), 0.5 mm noise.
    Bump: a spherical cap of 4 cm radius, 1.5 cm high.
    Small blob: a 1 cm ball of 80 points 6 cm from the bump. Outliers: 40 uniform points in the volume.
    """
    rng = np.random.default_rng(seed)
    axis = np.arange(-0.1, 0.1, 0.002)
    xy = np.stack(np.meshgrid(axis, axis), axis=-1).reshape(-1, 2)
    r_base, height = 0.04, 0.015
    sphere_r = (r_base**2 + height**2) / (2 * height)
    on_bump = np.linalg.norm(xy, axis=1) < r_base
    z = np.where(on_bump, np.sqrt(np.maximum(sphere_r**2 - (xy**2).sum(axis=1), 0.0)) - (sphere_r - height), 0.0)
    surface = np.column_stack([xy, z + rng.normal(scale=5e-4, size=len(xy))])
    labels = np.where(on_bump, 1, 0)
    blob = rng.normal(scale=0.003, size=(80, 3)) + [0.07, 0.0, 0.012]
    outliers = rng.uniform([-0.1, -0.1, 0.005], [0.1, 0.1, 0.05], size=(40, 3))
    points = np.vstack([surface, blob, outliers])
    labels = np.concatenate([labels, np.full(80, 2), np.full(40, 3)])
    heights = np.concatenate([z, blob[:, 2], outliers[:, 2]])
    rotation = Rotation.from_euler("xyz", [25, -10, 40], degrees=True)
    return rotation.apply(points) + [0.02, -0.03, 0.3], labels, heights, rotation


def test_keeps_the_bump_and_drops_plane_blob_and_outliers():
    points, labels, heights, rotation = synthetic_cloud()
    colors = np.zeros((len(points), 3), np.uint8)
    colors[:, 0] = labels * 60
    result = segment_tissue(points, colors)
    kept = labels[result.mask]
    precision = np.mean(kept == 1)
    recall_above_rim = np.mean(result.mask[(labels == 1) & (heights > 0.005)])
    assert precision > 0.99 and recall_above_rim > 0.99
    assert result.n_clusters >= 2 and result.n_plane_inliers > 0.9 * np.sum(labels == 0)
    np.testing.assert_allclose(abs(result.plane[:3] @ rotation.apply([0.0, 0.0, 1.0])), 1.0, atol=1e-3)
    np.testing.assert_array_equal(result.points, points[result.mask])
    np.testing.assert_array_equal(result.colors, colors[result.mask])
    again = segment_tissue(points, colors)
    np.testing.assert_array_equal(again.mask, result.mask)
    np.testing.assert_array_equal(again.plane, result.plane)
    assert result.plane[3] >= 0


def test_plane_only_gives_an_empty_mask_and_bad_input_is_refused():
    points, labels, _, _ = synthetic_cloud()
    result = segment_tissue(points[labels == 0], config=SegmentationConfig(plane_distance_m=0.003))
    assert result.points.shape == (0, 3) and result.colors is None
    with pytest.raises(ValueError, match="at least 3 points"):
        segment_tissue(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        segment_tissue(np.array([[0.0, 0.0, np.nan]] * 5))
    with pytest.raises(ValueError, match="colors must be uint8"):
        segment_tissue(points, np.zeros((len(points), 3)))
    with pytest.raises(ValueError, match="cluster_eps_m"):
        SegmentationConfig(cluster_eps_m=0.0)
