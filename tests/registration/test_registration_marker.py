"""The simulated registration view and the bead detector: the detected centre against the rendered truth,
the surface plane and tissue centre against the simulator's camera pose, the wrong-detection schedule."""

import numpy as np
import pytest

from bro_console.camera.marker import detect_bead
from bro_console.core.registration import plane_frame, transform_points
from bro_console.registration.procedure import fit_surface, registration_poses
from bro_console.sim.config import load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.marker import MarkerScene, MarkerSimConfig


@pytest.fixture(scope="module")
def world():
    return SimulatedDissection.sample(load_scene_config("box"), 1)


@pytest.mark.parametrize("centre", [(0.0, 0.0, 0.07), (0.03, 0.02, 0.05), (-0.025, -0.03, 0.09)])
def test_bead_centre_is_found_within_a_fifth_of_a_millimetre(world, centre):
    scene = MarkerScene(world.camera, world.surface(), MarkerSimConfig(depth_noise_m=0.0003, seed=2))
    detection = detect_bead(scene.render(np.array(centre)))
    truth = transform_points(np.linalg.inv(world.camera.camera_to_scene), np.array([centre]))[0]
    assert detection is not None and detection.n_points > 30
    assert np.linalg.norm(detection.centre - truth) < 2e-4


def test_no_bead_no_detection(world):
    assert detect_bead(MarkerScene(world.camera, world.surface()).render(None)) is None


def test_surface_plane_and_tissue_centre_match_the_simulated_camera(world):
    fit = fit_surface(MarkerScene(world.camera, world.surface()).render(np.array([0.0, 0.0, 0.07])))
    estimated = plane_frame(fit.plane, fit.tissue_centre)
    truth = world.camera.camera_to_scene
    normal_error = np.degrees(np.arccos(np.linalg.inv(estimated)[:3, 2] @ np.linalg.inv(truth)[:3, 2]))
    assert normal_error < 0.05
    scene_origin = np.linalg.inv(truth)[:3, 3]  # in the camera frame
    assert np.linalg.norm(transform_points(estimated, scene_origin[None])) < 1e-3
    assert fit.camera_height_m == pytest.approx(truth[2, 3], abs=1e-4)  # the camera's height above z = 0


def test_wrong_detections_are_ten_percent_evenly_spread(world):
    scene = MarkerScene(world.camera, world.surface(), MarkerSimConfig(wrong_fraction=0.1, seed=3))
    frames = [scene.render(np.array([0.0, 0.0, 0.07])) for _ in range(20)]
    assert scene.wrong_frames == [4, 14]
    truth = transform_points(np.linalg.inv(world.camera.camera_to_scene), np.array([[0.0, 0.0, 0.07]]))[0]
    errors = [np.linalg.norm(detect_bead(f).centre - truth) for f in frames]
    assert all(errors[k] > 0.009 for k in (4, 14)) and max(np.delete(errors, [4, 14])) < 3e-4


def test_pose_grid_is_a_snake_of_18_well_spread_poses():
    start = np.eye(4)
    start[:3, 3] = [0.0, 0.0, 0.07]
    goals = registration_poses(start)
    assert goals.shape == (18, 4, 4) and np.all(goals[:, :3, :3] == np.eye(3))
    steps = np.linalg.norm(np.diff(goals[:, :3, 3], axis=0), axis=1)
    assert steps.max() == pytest.approx(0.03)  # neighbours only (0.025 in x, y; 0.03 between the layers)
    singular = np.linalg.svd(goals[:, :3, 3] - goals[:, :3, 3].mean(0), compute_uv=False)
    assert singular.min() > 0.05  # spread in all three directions
