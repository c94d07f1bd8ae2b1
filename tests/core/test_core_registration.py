"""Registration maths against known random transforms and independent formulas (SVD Kabsch, plane algebra)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bro_console.core.registration import (RigidFitConfig, footprint_centre, plane_frame, residuals,
                                           rigid_transform, robust_rigid_transform, transform_points)


def random_transform(rng):
    transform = np.eye(4)
    transform[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    transform[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return transform


def svd_kabsch(a, b):
    """The textbook SVD solution (Umeyama 1991 without scale), as an independent reference."""
    a_bar, b_bar = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((b - b_bar).T @ (a - a_bar))
    d = np.sign(np.linalg.det(u @ vt))
    rotation = u @ np.diag([1.0, 1.0, d]) @ vt
    return rotation, b_bar - rotation @ a_bar


@pytest.mark.parametrize("seed", range(5))
def test_rigid_transform_recovers_a_random_transform_exactly(seed):
    rng = np.random.default_rng(seed)
    truth = random_transform(rng)
    a = rng.uniform(-0.05, 0.05, (10, 3))
    np.testing.assert_allclose(rigid_transform(a, transform_points(truth, a)), truth, atol=1e-12)


def test_rigid_transform_with_noise_matches_the_svd_solution():
    rng = np.random.default_rng(11)
    truth = random_transform(rng)
    a = rng.uniform(-0.05, 0.05, (20, 3))
    b = transform_points(truth, a) + rng.normal(0, 0.001, a.shape)
    fit = rigid_transform(a, b)
    rotation, translation = svd_kabsch(a, b)
    np.testing.assert_allclose(fit[:3, :3], rotation, atol=1e-10)
    np.testing.assert_allclose(fit[:3, 3], translation, atol=1e-10)
    np.testing.assert_allclose(residuals(fit, a, b), np.linalg.norm(b - a @ rotation.T - translation, axis=1))


def test_rigid_transform_refuses_collinear_and_mismatched_points():
    line = np.outer(np.linspace(0, 1, 5), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        rigid_transform(line, line)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        rigid_transform(np.zeros((4, 3)), np.zeros((5, 3)))


@pytest.mark.parametrize("seed", range(5))
def test_robust_fit_ignores_ten_percent_wrong_pairs(seed):
    rng = np.random.default_rng(100 + seed)
    truth = random_transform(rng)
    a = rng.uniform(-0.03, 0.03, (20, 3))
    b = transform_points(truth, a) + rng.normal(0, 0.0003, a.shape)
    wrong = rng.choice(20, 2, replace=False)
    b[wrong] += rng.uniform(0.01, 0.03, (2, 3)) * rng.choice([-1, 1], (2, 3))
    fit = robust_rigid_transform(a, b)
    assert set(np.flatnonzero(~fit.inliers)) == set(wrong)
    rotation, translation = svd_kabsch(a[fit.inliers], b[fit.inliers])
    np.testing.assert_allclose(fit.transform[:3, :3], rotation, atol=1e-10)
    np.testing.assert_allclose(fit.transform[:3, 3], translation, atol=1e-10)
    r_in = np.linalg.norm(b - transform_points(fit.transform, a), axis=1)[fit.inliers]
    assert fit.rms_m == pytest.approx(np.sqrt(np.mean(r_in ** 2)))
    assert fit.max_m == pytest.approx(r_in.max())
    assert np.linalg.norm(fit.transform[:3, 3] - truth[:3, 3]) < 1e-3


def test_robust_fit_fails_when_too_few_pairs_agree():
    rng = np.random.default_rng(3)
    a = rng.uniform(-0.03, 0.03, (8, 3))
    with pytest.raises(ValueError, match="agree on one rigid transform within 3 mm"):
        robust_rigid_transform(a, rng.uniform(-0.03, 0.03, (8, 3)), RigidFitConfig(min_inliers=6))


def test_plane_frame_puts_the_plane_at_z0_the_camera_above_and_x_along_the_hint():
    rng = np.random.default_rng(5)
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    d = -0.2  # the camera (origin) is on the -normal side: the frame must flip the normal towards it
    centre = -d * normal + np.cross(normal, [0.3, 0.1, 0.5]) * 0.1 + 0.004 * normal  # 4 mm off the plane
    frame = plane_frame(np.append(normal, d), centre)
    assert np.allclose(frame[:3, :3] @ frame[:3, :3].T, np.eye(3)) and np.linalg.det(frame[:3, :3]) > 0
    on_plane = -d * normal + np.cross(normal, rng.normal(size=(10, 3)))  # n . p + d = 0
    assert np.allclose(transform_points(frame, on_plane)[:, 2], 0.0, atol=1e-12)
    assert transform_points(frame, np.zeros((1, 3)))[0, 2] == pytest.approx(0.2)
    projected = centre - 0.004 * normal
    np.testing.assert_allclose(transform_points(frame, projected[None])[0], 0.0, atol=1e-12)
    x_axis = frame[0, :3]  # scene x in camera coordinates (first row of R^T... = first column of R)
    expected = np.array([1.0, 0, 0]) - normal[0] * normal
    np.testing.assert_allclose(x_axis, expected / np.linalg.norm(expected), atol=1e-12)


def test_footprint_centre_of_a_box_seen_from_the_side_is_its_middle():
    rng = np.random.default_rng(8)
    truth = random_transform(rng)  # scene -> camera
    top = np.column_stack([rng.uniform(-0.04, 0.04, 400), rng.uniform(-0.03, 0.03, 400), np.full(400, 0.01)])
    side = np.column_stack([rng.uniform(-0.04, 0.04, 200), np.full(200, -0.03), rng.uniform(0, 0.01, 200)])
    top[:4, :2] = [[-0.04, -0.03], [0.04, 0.03], [-0.04, 0.03], [0.04, -0.03]]  # the corners are seen
    camera_points = transform_points(truth, np.vstack([top, side]))
    normal = truth[:3, 2]
    plane = np.append(normal, -normal @ truth[:3, 3])
    centre = footprint_centre(camera_points, plane, x_hint=truth[:3, 0])
    np.testing.assert_allclose(centre, truth[:3, 3], atol=1e-12)
    assert np.linalg.norm(np.vstack([top, side]).mean(0)[:2]) > 0.005  # the centroid would be off
