"""The calibration file, solving from raw inputs, the RMS gate, the session-start check and the projection
(synthetic measurements of a known truth; no robot)."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bro_console.camera.calibration import load_camera_to_scene
from bro_console.camera.frames import CameraIntrinsics
from bro_console.registration.calibration import (CalibrationError, RegistrationInputs, SolveConfig, load_registration,
                                                  save_registration, solve_registration)
from bro_console.registration.checks import project_tool_tip, tip_check


def truth_and_inputs(seed, noise_m=0.0002, wrong=(), offset=(0.0, 0.0, 0.0)):
    """A camera 25 cm above a tilted surface, an arm somewhere, 18 tip poses and their marker detections."""
    rng = np.random.default_rng(seed)
    camera_from_scene = np.eye(4)
    camera_from_scene[:3, :3] = Rotation.from_euler("x", 180 - rng.uniform(20, 40), degrees=True).as_matrix()
    camera_from_scene[:3, 3] = [0.0, 0.0, 0.25]
    camera_from_arm = np.eye(4)
    camera_from_arm[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    camera_from_arm[:3, 3] = [*rng.uniform(-0.05, 0.05, 2), 0.2]  # the marker in front of the camera
    poses = np.tile(np.eye(4), (18, 1, 1))
    poses[:, :3, :3] = Rotation.random(random_state=rng).as_matrix()
    poses[:, :3, 3] = rng.uniform(-0.03, 0.03, (18, 3))
    marker = (poses @ np.append(offset, 1.0))[:, :3]
    detections = marker @ camera_from_arm[:3, :3].T + camera_from_arm[:3, 3] + rng.normal(0, noise_m, (18, 3))
    for i in wrong:
        detections[i] += [0.02, -0.01, 0.01]
    normal = camera_from_scene[:3, 2]
    plane = np.append(normal, -normal @ camera_from_scene[:3, 3])
    inputs = RegistrationInputs(plane, camera_from_scene[:3, 3], poses, detections, np.array(offset))
    return np.linalg.inv(camera_from_scene), camera_from_arm, inputs


def test_solve_recovers_the_truth_and_flags_the_wrong_detections():
    camera_to_scene, camera_from_arm, inputs = truth_and_inputs(1, wrong=(3, 11), offset=(0.0, 0.002, 0.004))
    reg = solve_registration(inputs, arm="PSM1", camera_serial="123")
    np.testing.assert_allclose(reg.camera_to_scene[:3, 3], camera_to_scene[:3, 3], atol=1e-9)
    assert np.allclose(reg.camera_to_scene[2, :3], camera_to_scene[2, :3], atol=1e-9)  # the plane's normal
    truth = camera_to_scene @ camera_from_arm
    assert np.linalg.norm(reg.scene_from_arm[:3, 3] - truth[:3, 3]) < 3e-4
    assert [i for i, inlier in enumerate(reg.residuals.inliers) if not inlier] == [3, 11]
    assert reg.residuals.per_point_mm[3] > 15 and 0.1 < reg.residuals.rms_mm < 0.6


def test_file_round_trip_and_re_solve(tmp_path):
    _, _, inputs = truth_and_inputs(2, wrong=(5,))
    inputs.detections[7] = np.nan  # a missed detection is stored as null
    reg = solve_registration(inputs, arm="PSM2", camera_serial=None, created="2026-01-02T03:04:05+00:00")
    path = tmp_path / "calibration.json"
    save_registration(reg, path)
    content = json.loads(path.read_text())
    assert content["schema_version"] == 1 and content["arm"] == "PSM2" and content["inputs"]["detections_camera_m"][7] is None
    back = load_registration(path)
    np.testing.assert_array_equal(back.scene_from_arm, reg.scene_from_arm)
    np.testing.assert_array_equal(back.inputs.tip_poses, inputs.tip_poses)
    assert back.residuals == reg.residuals and back.created == reg.created
    again = solve_registration(back.inputs, arm=back.arm, camera_serial=back.camera_serial, config=back.config)
    np.testing.assert_allclose(again.scene_from_arm, reg.scene_from_arm, atol=1e-12)
    np.testing.assert_array_equal(load_camera_to_scene(path), reg.camera_to_scene)  # the camera part, old reader


def test_rms_above_the_threshold_is_refused_with_the_numbers():
    _, _, inputs = truth_and_inputs(3, noise_m=0.0008)
    with pytest.raises(CalibrationError, match=r"registration RMS \d\.\d\d mm .* exceeds the 1 mm threshold; not written"):
        solve_registration(inputs, arm="PSM1", camera_serial=None, config=SolveConfig(max_rms_m=0.001))


def test_a_file_without_schema_version_is_not_a_registration(tmp_path):
    path = tmp_path / "old.json"
    path.write_text(json.dumps({"camera_to_scene": np.eye(4).tolist()}))
    with pytest.raises(CalibrationError, match="no schema_version.*bro-console calibrate"):
        load_registration(path)


def test_tip_check_warns_beyond_3_mm_and_projection_matches_the_pinhole():
    camera_to_scene, camera_from_arm, inputs = truth_and_inputs(4, noise_m=0.0)
    reg = solve_registration(inputs, arm="PSM1", camera_serial=None)
    home = inputs.tip_poses[0]
    marker = (camera_from_arm @ home @ [0, 0, 0, 1.0])[:3]
    ok = tip_check(reg, marker + [0.001, 0.0, 0.0], home)
    assert ok.warning is None and ok.distance_mm == pytest.approx(1.0, abs=1e-6)
    moved = tip_check(reg, marker + [0.0, 0.004, 0.0], home)
    assert moved.distance_mm == pytest.approx(4.0, abs=1e-6) and "4.0 mm" in moved.warning
    assert "not visible" in tip_check(reg, None, home).warning
    k = CameraIntrinsics(640, 480, 600.0, 610.0, 320.0, 240.0)
    u, v = project_tool_tip(reg, home, k)
    pixel = k.matrix() @ marker
    assert (u, v) == pytest.approx(tuple(pixel[:2] / pixel[2]), abs=1e-6)


def test_serve_on_a_real_dvrk_without_a_calibration_refuses_to_start_naming_the_flag(tmp_path, capsys):
    from bro_console.cli import main

    assert main(["serve", "--robot", "dvrk", "--port", "0", "--session", str(tmp_path / "s.db")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("bro-console serve: --robot dvrk needs --calibration FILE")
    assert not (tmp_path / "s.db").exists()


def test_serve_reads_the_calibration_file_and_names_it_when_it_is_not_one(tmp_path, capsys):
    from bro_console.cli import main

    (tmp_path / "old.json").write_text(json.dumps({"camera_to_scene": np.eye(4).tolist()}))
    assert main(["serve", "--robot", "dvrk", "--port", "0", "--calibration", str(tmp_path / "old.json")]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith(f"bro-console serve: --calibration {tmp_path / 'old.json'}: ") and "schema_version" in line
