"""A retraction turned into waypoints: grasp, carry along the goal-shape arc, hold."""

from __future__ import annotations

import numpy as np
import pytest

from bro_console.core.retraction import RetractionPlane, goal_shape
from bro_console.robot.kinematics import PsmKinematics
from bro_console.robot.trajectory import (
    JAW_CLOSED_RAD,
    JAW_OPEN_RAD,
    default_grasp_point,
    plan_retraction_trajectory,
)


@pytest.fixture(scope="module")
def kinematics() -> PsmKinematics:
    return PsmKinematics()


def test_robot_trajectory_follows_the_goal_shape_arc(kinematics):
    plane = RetractionPlane.from_angle(0.4, -0.01)
    grasp = np.array([0.05, 0.02, 0.012])
    trajectory = plan_retraction_trajectory(grasp, plane, kinematics, n_carry_waypoints=10)
    np.testing.assert_allclose(trajectory.positions[0], grasp + [0, 0, 0.02])
    np.testing.assert_allclose(trajectory.positions[trajectory.grasp_index], grasp)
    np.testing.assert_allclose(trajectory.positions[-1], goal_shape(grasp[None], plane)[0], atol=1e-12)
    # every carry waypoint stays at the grasp point's distance from the hinge line (a circular arc)
    hinge_point, hinge_direction = plane.hinge_point(), plane.hinge_direction()

    def radius(p: np.ndarray) -> float:
        v = p - hinge_point
        return float(np.linalg.norm(v - (v @ hinge_direction) * hinge_direction))

    radii = [radius(p) for p in trajectory.carry_positions]
    np.testing.assert_allclose(radii, radius(grasp), atol=1e-12)
    # jaw: open on the way in, closed from the grasp on
    assert np.all(trajectory.jaw_rad[:2] == JAW_OPEN_RAD) and np.all(trajectory.jaw_rad[2:] == JAW_CLOSED_RAD)
    # orientations are reachable tool poses
    for pose in trajectory.poses():
        q = kinematics.wrist_straight_joints(pose[:3, 3])
        np.testing.assert_allclose(kinematics.forward(q)[:3, :3], pose[:3, :3], atol=1e-9)


def test_robot_default_grasp_point_is_the_far_top_edge():
    plane = RetractionPlane((1.0, 0.0), 0.0)
    xs, ys = np.meshgrid(np.linspace(-0.05, 0.05, 11), np.linspace(-0.03, 0.03, 7))
    points = np.concatenate([np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], axis=1) for z in (0.0, 0.01)])
    grasp = default_grasp_point(points, plane)
    assert np.isclose(grasp[0], 0.05) and np.isclose(grasp[2], 0.01)
    with pytest.raises(ValueError, match="lifts none"):
        default_grasp_point(points, RetractionPlane((1.0, 0.0), 0.2))


def test_robot_trajectory_rejects_bad_requests(kinematics):
    plane = RetractionPlane((1.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="lifted side"):
        plan_retraction_trajectory(np.array([-0.02, 0.0, 0.01]), plane, kinematics)
    with pytest.raises(ValueError, match="unreachable"):  # 35 cm from the hinge: the arc leaves the reach
        plan_retraction_trajectory(np.array([0.35, 0.0, 0.0]), plane, kinematics)
    with pytest.raises(ValueError, match="grasp_point"):
        plan_retraction_trajectory(np.array([np.nan, 0.0, 0.0]), plane, kinematics)
