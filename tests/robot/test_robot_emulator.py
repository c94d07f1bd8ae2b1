"""The emulated PSM's behaviour without ROS: states, bounded-speed move_cp, jaw, refusals; and its command."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from bro_console.cli import build_parser
from bro_console.robot.dh_kinematics import DhKinematics
from bro_console.robot.emulator import EmulatedPsm, EmulatorConfig
from bro_console.robot.psm_model import JAW_LIMITS_RAD
from bro_console.robot.ros_processes import free_port, ros_environment


def homed_arm(config: EmulatorConfig) -> EmulatedPsm:
    arm = EmulatedPsm(DhKinematics(scene_from_base=np.eye(4)), config, initial_joints=np.array([0.2, -0.1, 0.05, 0, 0, 0]))
    arm.state_command("home")  # ignored: not enabled yet
    assert not arm.step(0.01).is_busy
    arm.state_command("enable")
    arm.state_command("home")
    for _ in range(1000):
        if arm.step(0.01).is_homed:
            break
    snapshot = arm.step(0.01)
    assert snapshot.is_homed and not snapshot.is_busy and snapshot.state == "ENABLED"
    np.testing.assert_allclose(snapshot.measured_js, config.home_joints, atol=1e-12)
    return arm


def test_robot_emulator_follows_move_cp_at_bounded_speed():
    config = EmulatorConfig(max_speed_m_s=0.05)
    arm = homed_arm(config)
    kinematics = arm.kinematics
    goal = kinematics.forward(np.array([0.3, 0.2, 0.15, 0.4, -0.2, 0.1]))
    start = arm.step(0.01).measured_cp
    assert arm.move_cp(goal)
    positions, dt = [start[:3, 3]], 0.01
    for _ in range(2000):
        snapshot = arm.step(dt)
        positions.append(snapshot.measured_cp[:3, 3])
        if not snapshot.is_busy:
            break
    assert not snapshot.is_busy
    np.testing.assert_allclose(snapshot.measured_cp, goal, atol=1e-6)
    speeds = np.linalg.norm(np.diff(positions, axis=0), axis=1) / dt
    assert speeds.max() <= config.max_speed_m_s * 1.01
    distance = np.linalg.norm(goal[:3, 3] - start[:3, 3])
    assert len(positions) - 1 >= distance / config.max_speed_m_s / dt - 1
    kinematics.limits.check(snapshot.measured_js)


def test_robot_emulator_refuses_what_a_dvrk_refuses():
    arm = EmulatedPsm(DhKinematics(scene_from_base=np.eye(4)))
    reachable = arm.kinematics.forward(np.array([0.1, 0.1, 0.1, 0.0, 0.0, 0.0]))
    assert not arm.move_cp(reachable)  # disabled
    arm = homed_arm(EmulatorConfig())
    far = np.eye(4)
    far[2, 3] = -0.5  # beyond the insertion range
    assert not arm.move_cp(far)
    assert not arm.step(0.01).is_busy
    arm.jaw_move_jp(10.0)
    for _ in range(200):
        jaw = arm.step(0.01).jaw_rad
    assert jaw == JAW_LIMITS_RAD[1]
    arm.state_command("disable")
    assert arm.step(0.01).state == "DISABLED" and not arm.move_cp(reachable)


def test_robot_emulator_command_is_registered():
    args = build_parser().parse_args(["dvrk-emulator", "--arm", "PSM2", "--max-speed", "0.1"])
    assert args.arm == "PSM2" and args.max_speed == 0.1 and args.rate == 100.0


def test_robot_emulator_command_without_master_says_so():
    env = ros_environment(f"http://127.0.0.1:{free_port()}/")
    result = subprocess.run([sys.executable, "-m", "bro_console.cli", "dvrk-emulator"], env=env,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "no ROS master answers" in result.stderr
