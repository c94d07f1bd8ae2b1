"""Inverse kinematics round trip, joint limits, and the reach of the default RCM placement."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from bro_console.robot.kinematics import (
    TISSUE_FOOTPRINT_HALF_WIDTH_M,
    WORKSPACE_LOWER_M,
    WORKSPACE_UPPER_M,
    JointLimitError,
    PsmKinematics,
)


@pytest.fixture(scope="module")
def kinematics() -> PsmKinematics:
    return PsmKinematics()


def test_robot_ik_round_trip(kinematics):
    rng = np.random.default_rng(11)
    lower, upper = kinematics.limits.lower, kinematics.limits.upper
    # keep targets away from the insertion's lower limit, where the tip sits inside the cannula
    samples = rng.uniform(lower + [0, 0, 0.03, 0, 0, 0], upper, size=(20, 6))
    for q in samples:
        target = kinematics.forward(q)
        result = kinematics.inverse(target)
        assert result.converged, (q, result)
        kinematics.limits.check(result.q)  # within limits
        reached = kinematics.forward(result.q)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-6
        assert np.abs(reached[:3, :3] - target[:3, :3]).max() < 1e-5


def test_robot_ik_of_unreachable_pose_is_reported(kinematics):
    target = np.eye(4)
    target[:3, 3] = kinematics.scene_from_base[:3, 3] + [0.0, 0.0, -0.5]  # 0.5 m below the RCM: too far
    result = kinematics.inverse(target, restarts=2)
    assert not result.converged and result.position_error_m > 0.2
    kinematics.limits.check(result.q)  # the best effort still respects the limits


def test_robot_joint_limits_rejected_and_clamped(kinematics):
    q = np.array([0.0, np.deg2rad(60.0), 0.3, 0.0, 0.0, np.deg2rad(-90.0)])
    with pytest.raises(JointLimitError, match="outer_pitch.*outer_insertion.*outer_wrist_yaw"):
        kinematics.limits.check(q)
    result = kinematics.limits.clamp(q)
    np.testing.assert_array_equal(result.violated, [False, True, True, False, False, True])
    np.testing.assert_allclose(result.q[[1, 2, 5]], [np.deg2rad(53.0), 0.24, np.deg2rad(-80.0)])
    assert len(result.violations) == 3
    np.testing.assert_array_equal(kinematics.limits.check(result.q), result.q)


def test_robot_wrist_straight_solution_is_exact(kinematics):
    rng = np.random.default_rng(5)
    for position in rng.uniform([-0.06, -0.06, 0.0], [0.06, 0.06, 0.1], size=(20, 3)):
        q = kinematics.wrist_straight_joints(position)
        np.testing.assert_allclose(q[3:], 0.0)
        np.testing.assert_allclose(kinematics.forward(q)[:3, 3], position, atol=1e-7)
        # the approach axis (tip z) points along the shaft, away from the RCM
        approach = position - kinematics.scene_from_base[:3, 3]
        np.testing.assert_allclose(kinematics.forward(q)[:3, 2], approach / np.linalg.norm(approach), atol=1e-7)


def test_robot_default_placement_reaches_the_tissue_workspace(kinematics):
    # all of the 15 x 15 cm footprint, z 0..0.12, and 97 % of the full 20 x 20 x 12 cm box
    half = TISSUE_FOOTPRINT_HALF_WIDTH_M
    footprint = itertools.product(np.linspace(-half, half, 7), np.linspace(-half, half, 7),
                                  np.linspace(WORKSPACE_LOWER_M[2], WORKSPACE_UPPER_M[2], 7))
    for position in footprint:
        kinematics.wrist_straight_joints(np.array(position))  # raises if outside the limits
    box = list(itertools.product(*(np.linspace(lo, hi, n) for lo, hi, n in
                                   zip(WORKSPACE_LOWER_M, WORKSPACE_UPPER_M, (11, 11, 7)))))
    reached = 0
    for position in box:
        try:
            kinematics.wrist_straight_joints(np.array(position))
            reached += 1
        except JointLimitError:
            pass
    assert reached / len(box) > 0.97
    # full-pose IK agrees at a few footprint points
    for position in ([0.05, -0.05, 0.0], [-0.07, 0.07, 0.1], [0.0, 0.0, 0.12]):
        target = kinematics.wrist_straight_pose(np.array(position))
        assert kinematics.inverse(target).converged


def test_robot_inverse_rejects_bad_targets(kinematics):
    with pytest.raises(ValueError, match="target must have shape"):
        kinematics.inverse(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="orthonormal"):
        kinematics.inverse(bad)
    with pytest.raises(ValueError, match="position must"):
        kinematics.wrist_straight_joints(np.array([np.nan, 0.0, 0.0]))
