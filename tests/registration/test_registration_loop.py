"""A loop step on a registered emulated dVRK: the arm stands at a non-default true placement, the loop knows
only the calibration measured of it, and the tool tip still closes its jaw within 2 mm of the planned grasp
point, measured in the simulator's truth. The grasp is observed on the arm's own CRTK topics."""

from __future__ import annotations

import shutil
import threading

import numpy as np
import pytest
from waits import wait_until

from bro_console.camera.frames import depth_to_cloud
from bro_console.core.retraction import RetractionPlane
from bro_console.loop.gates import Decision
from bro_console.loop.settings import LoopSettings
from bro_console.loop.shared_state import Decide
from bro_console.registration.calibration import solve_registration
from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM
from bro_console.robot.trajectory import JAW_OPEN_RAD, default_grasp_point
from bro_console.sim.config import load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.marker import MarkerSimConfig

pytestmark = pytest.mark.skipif(shutil.which("rosmaster") is None, reason="rosmaster is not installed")

SCENE, SEED = "box", 1


def test_a_calibrated_retraction_grasps_within_2_mm_of_the_plan_in_truth(untrained_ensemble):
    from bro_console.loop.emulated_dvrk import calibrated_camera, emulated_dvrk_loop
    from bro_console.registration.emulated import emulated_marker_camera
    from bro_console.registration.procedure import ProcedureConfig, measure_registration
    from bro_console.robot.dvrk import DvrkDriver, DvrkDriverConfig
    from bro_console.robot.ros_processes import EmulatorProcess, shared_rosmaster

    master = shared_rosmaster()
    world = SimulatedDissection.sample(load_scene_config(SCENE), SEED)
    truth = DEFAULT_SCENE_FROM_RCM.copy()  # the arm's base 9 mm off and turned 4 deg about z
    turn = np.deg2rad(4.0)
    truth[:3, :] = np.array([[np.cos(turn), -np.sin(turn), 0], [np.sin(turn), np.cos(turn), 0], [0, 0, 1]]) @ truth[:3, :]
    truth[:3, 3] += [0.006, -0.005, 0.004]

    # the calibration's poses are read at rest, so its moves go at 3x the calibrate command's cap (saves ~3 s)
    emulator = EmulatorProcess(master.uri, "PSM1", ("--max-speed", "0.6"))
    emulator.start()
    try:
        driver = DvrkDriver.over_ros1("PSM1", config=DvrkDriverConfig(max_speed_m_s=0.3, max_step_m=0.01))
        read, _ = emulated_marker_camera(world, driver, truth, MarkerSimConfig(wrong_fraction=0.1))
        registration = solve_registration(measure_registration(driver, read, ProcedureConfig(settle_s=0.0)).inputs,
                                          arm="PSM1", camera_serial=None)
    finally:
        emulator.stop()

    settings = LoopSettings(max_steps=1, mc_samples=50, plane_samples=200, seed=1)
    session = emulated_dvrk_loop(SCENE, SEED, settings, classifier=untrained_ensemble, master_uri=master.uri,
                                 registration=registration)
    try:
        transport = session.loop.driver.transport
        samples: list[tuple[np.ndarray, float]] = []
        answered: set[int] = set()
        worker = threading.Thread(target=session.loop.step)
        worker.start()

        def sampled_until_done() -> bool:  # the arm's tool tip and jaw, every 5 ms while the step runs
            pose, jaw = transport.measured_cp(), transport.jaw_measured_js()
            if pose is not None and jaw is not None:
                samples.append((pose.pose[:3, 3].copy(), float(jaw.positions[0])))
            snap = session.loop.snapshot()
            if snap.gate == "cut" and snap.gate_id not in answered:  # the retraction is measured: "not cut"
                answered.add(snap.gate_id)
                session.loop.put(Decide(Decision("cut", "skip", "test", gate_id=snap.gate_id, revision=snap.revision)))
            return not worker.is_alive()

        wait_until(sampled_until_done, 300.0, "the step with the registered arm", poll_s=0.005)
        worker.join()
        record = session.loop.last_record
        assert record is not None and record.executed.performed
    finally:
        session.loop.emergency_stop()
        session.loop.events.close()
        session.close()

    opened = next(i for i, (_, jaw) in enumerate(samples) if jaw > JAW_OPEN_RAD - np.deg2rad(1))
    closing = next(i for i in range(opened, len(samples)) if samples[i][1] < JAW_OPEN_RAD - np.deg2rad(5))
    grasped_in_truth = (truth @ np.append(samples[closing][0], 1.0))[:3]

    observe, _ = calibrated_camera(world, registration)
    cloud, _ = depth_to_cloud(observe())  # what the loop saw, in the calibrated scene frame
    a, b, c = record.executed.plane
    planned = default_grasp_point(cloud, RetractionPlane(np.array([a, b]), c))
    planned_in_truth = (world.camera.camera_to_scene @ np.linalg.inv(registration.camera_to_scene)
                        @ np.append(planned, 1.0))[:3]
    error_m = np.linalg.norm(grasped_in_truth - planned_in_truth)
    uncalibrated = (truth @ np.linalg.inv(DEFAULT_SCENE_FROM_RCM) @ np.append(planned_in_truth, 1.0))[:3]
    print(f"grasp {error_m * 1e3:.2f} mm from the plan in truth; the nominal placement would miss by "
          f"{np.linalg.norm(uncalibrated - planned_in_truth) * 1e3:.1f} mm")
    assert error_m < 0.002
    assert np.linalg.norm(uncalibrated - planned_in_truth) > 0.005  # the test tells a registered arm from an assumed one
