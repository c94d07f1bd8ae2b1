"""The generated PSM URDF against an independent modified-DH implementation, and its rendering geometry."""

from __future__ import annotations

import numpy as np
import pytest

from bro_console.robot.arm_mesh import ArmMesh
from bro_console.robot.dh_kinematics import DhKinematics
from bro_console.robot.kinematics import DEFAULT_SCENE_FROM_RCM, PsmKinematics
from bro_console.robot.psm_model import TIP_LINK, default_urdf_path, psm_urdf_text

# The facts sheet's table, typed in again here (not imported) so the test is independent of the model.
DH_TABLE = [  # alpha, a, theta offset, d offset, prismatic
    (np.pi / 2, 0.0, np.pi / 2, 0.0, False),
    (-np.pi / 2, 0.0, -np.pi / 2, 0.0, False),
    (np.pi / 2, 0.0, 0.0, -0.4318, True),
    (0.0, 0.0, 0.0, 0.4162, False),
    (-np.pi / 2, 0.0, -np.pi / 2, 0.0, False),
    (-np.pi / 2, 0.0091, -np.pi / 2, 0.0, False),
]
TIP = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
LOWER = np.deg2rad([-91, -53, 0, -260, -80, -80])
UPPER = np.deg2rad([91, 53, 0, 260, 80, 80])
LOWER[2], UPPER[2] = 0.0, 0.24


def dh_forward(q: np.ndarray) -> np.ndarray:
    """Tool-tip pose in the RCM frame by chaining Craig's RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    transform = np.eye(4)
    for (alpha, a, theta0, d0, prismatic), qi in zip(DH_TABLE, q):
        theta, d = (theta0, d0 + qi) if prismatic else (theta0 + qi, d0)
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
        transform = transform @ np.array([
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ])
    tip = np.eye(4)
    tip[:3, :3] = TIP
    return transform @ tip


def test_robot_committed_urdf_is_the_generated_one():
    assert default_urdf_path().read_text() == psm_urdf_text()


@pytest.mark.parametrize("model", [PsmKinematics, DhKinematics])
def test_robot_fk_matches_dh_table_at_sample_joints(model):
    kinematics = model(scene_from_base=np.eye(4))
    rng = np.random.default_rng(3)
    samples = np.vstack([np.zeros(6), LOWER, UPPER, rng.uniform(LOWER, UPPER, size=(50, 6))])
    poses = kinematics.forward_batch(samples)
    errors = [np.abs(pose - dh_forward(q)).max() for pose, q in zip(poses, samples)]
    assert max(errors) < 1e-6
    # zero pose: the tip is q3 - 0.4318 + 0.4162 + 0.0091 = -0.0065 m along the shaft (-z), inside the cannula
    np.testing.assert_allclose(poses[0][:3, 3], [0.0, 0.0, 0.0065], atol=1e-8)


def test_robot_dh_jacobian_matches_the_urdf_one():
    numpy_model, urdf_model = DhKinematics(), PsmKinematics()
    rng = np.random.default_rng(4)
    for q in rng.uniform(urdf_model.limits.lower, urdf_model.limits.upper, size=(20, 6)):
        np.testing.assert_allclose(numpy_model.jacobian(q)[0], urdf_model.jacobian(q)[0], atol=1e-7)


def test_robot_joint_limits_come_from_the_facts_sheet():
    kinematics = PsmKinematics()
    np.testing.assert_allclose(kinematics.limits.lower, LOWER, atol=1e-12)
    np.testing.assert_allclose(kinematics.limits.upper, UPPER, atol=1e-12)


def test_robot_arm_mesh_follows_the_kinematics():
    mesh = ArmMesh()
    kinematics = PsmKinematics()
    q = np.array([0.3, -0.2, 0.15, 0.5, 0.4, -0.3])
    transforms = mesh.link_transforms(q, jaw_rad=0.5)
    np.testing.assert_allclose(transforms[TIP_LINK], kinematics.forward(q), atol=1e-9)
    np.testing.assert_allclose(transforms["rcm"], DEFAULT_SCENE_FROM_RCM, atol=1e-12)
    # the jaw fingers open symmetrically about the tip's x axis
    a, b = transforms["jaw_a_link"][:3, :3], transforms["jaw_b_link"][:3, :3]
    assert np.isclose(np.arccos((np.trace(a.T @ b) - 1) / 2), 0.5, atol=1e-9)

    vertices, faces = mesh.triangles(q, jaw_rad=0.5)
    assert vertices.ndim == 2 and vertices.shape[1] == 3 and faces.shape[1] == 3 and faces.max() < len(vertices)
    # the shaft passes through the RCM: some vertex lies within the shaft radius of it
    rcm = DEFAULT_SCENE_FROM_RCM[:3, 3]
    assert np.linalg.norm(vertices - rcm, axis=1).min() < 0.0065
    # the tool tip's fingers are there: vertices within 1 cm of the tip
    tip = kinematics.forward(q)[:3, 3]
    assert np.sum(np.linalg.norm(vertices - tip, axis=1) < 0.01) >= 16
    # a different pose moves the mesh
    moved, _ = mesh.triangles(np.array([-0.3, 0.2, 0.05, 0.0, 0.0, 0.0]))
    assert np.abs(moved - vertices).max() > 0.05


def test_robot_bad_inputs_raise():
    kinematics = PsmKinematics()
    with pytest.raises(ValueError, match="q must"):
        kinematics.forward(np.zeros(5))
    with pytest.raises(ValueError, match="urdf_path"):
        PsmKinematics("/nonexistent.urdf")
    with pytest.raises(ValueError, match="q must"):
        ArmMesh().triangles(np.full(6, np.nan))
