"""Must-show of issue 15: calibration on the emulated PSM over a real ROS master, seen by the simulated
camera, with depth noise and 10 % wrong detections, recovers random true arm placements; the command
refuses a calibration above its RMS threshold and writes nothing."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bro_console.registration.calibration import load_registration, solve_registration
from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM
from bro_console.sim.config import load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.marker import MarkerSimConfig

pytestmark = pytest.mark.skipif(shutil.which("rosmaster") is None, reason="rosmaster is not installed")


def placement_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(mm, degrees) between two (4, 4) placements."""
    error = np.linalg.inv(truth) @ estimate
    return float(np.linalg.norm(error[:3, 3]) * 1e3), float(np.degrees(Rotation.from_matrix(error[:3, :3]).magnitude()))


@pytest.fixture(scope="module")
def driver():
    from bro_console.robot.dvrk import DvrkDriver, DvrkDriverConfig
    from bro_console.robot.ros_processes import EmulatorProcess, shared_rosmaster

    master = shared_rosmaster()
    # 3x the calibrate command's speed cap: every pose is read with the arm at rest (the driver converges first),
    # so the speed changes only how long the 19 moves of each placement take (about 6 s -> 2.6 s)
    emulator = EmulatorProcess(master.uri, "PSM1", ("--max-speed", "0.6"))
    emulator.start()
    yield DvrkDriver.over_ros1("PSM1", config=DvrkDriverConfig(max_speed_m_s=0.3, max_step_m=0.01))
    emulator.stop()


@pytest.fixture(scope="module")
def world():
    return SimulatedDissection.sample(load_scene_config("box"), 1)


@pytest.mark.parametrize("seed", range(5))
def test_calibration_recovers_a_random_arm_placement_despite_wrong_detections(driver, world, seed):
    from bro_console.registration.emulated import emulated_marker_camera, perturbed_placement
    from bro_console.registration.procedure import ProcedureConfig, measure_registration

    rng = np.random.default_rng(seed)
    truth = perturbed_placement(DEFAULT_SCENE_FROM_RCM, rng, translation_m=0.015, rotation_deg=8.0)
    read, scene = emulated_marker_camera(world, driver, truth, MarkerSimConfig(wrong_fraction=0.1, seed=seed))
    measurement = measure_registration(driver, read, ProcedureConfig(settle_s=0.0))
    registration = solve_registration(measurement.inputs, arm="PSM1", camera_serial=None)

    wrong_poses = [k - 1 for k in scene.wrong_frames]  # frame 0 is the surface's
    assert len(wrong_poses) / len(measurement.detections) >= 0.1
    assert [i for i, inlier in enumerate(registration.residuals.inliers) if not inlier] == wrong_poses
    millimetres, degrees = placement_error(registration.scene_from_arm, truth)
    assert millimetres < 1.0 and degrees < 0.5, (millimetres, degrees)
    normal = np.linalg.inv(registration.camera_to_scene)[:3, 2]
    true_normal = np.linalg.inv(world.camera.camera_to_scene)[:3, 2]
    assert np.degrees(np.arccos(min(1.0, normal @ true_normal))) < 0.5
    assert registration.residuals.rms_mm < 0.3


def _calibrate(tmp_path, *extra):
    command = [sys.executable, "-m", "bro_console.cli", "calibrate", "--robot", "dvrk-emulator", "--accept-plane",
               "--max-speed", "0.1", "--settle", "0", "--seed", "3", *extra]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, cwd=tmp_path)


def test_the_command_writes_a_calibration_of_the_true_placement(tmp_path):
    truth = DEFAULT_SCENE_FROM_RCM.copy()
    truth[:3, 3] += [0.008, -0.006, 0.004]
    (tmp_path / "placement.json").write_text(json.dumps({"scene_from_arm": truth.tolist()}))
    done = _calibrate(tmp_path, "--arm-placement", "placement.json", "--out", "calibration.json")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "rejected as wrong detections: poses [4, 14]" in done.stdout
    registration = load_registration(tmp_path / "calibration.json")
    assert placement_error(registration.scene_from_arm, truth)[0] < 1.0
    assert registration.arm == "PSM1" and len(registration.inputs.tip_poses) == 18


def test_the_command_refuses_a_calibration_above_the_rms_threshold(tmp_path):
    done = _calibrate(tmp_path, "--max-rms-mm", "0.01", "--out", "calibration.json")
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith("bro-console calibrate: registration RMS ") and "exceeds the 0.01 mm threshold; not written" in line
    assert "(--out calibration.json not written)" in line
    assert not (tmp_path / "calibration.json").exists()
