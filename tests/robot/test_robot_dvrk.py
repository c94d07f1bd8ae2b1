"""DvrkDriver against the emulated PSM over a real ROS master: motion, faults, safety, operator hand-off."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from bro_console.core.retraction import RetractionPlane
from bro_console.robot.dh_kinematics import DhKinematics
from bro_console.robot.driver import DriverFault, OperatorCuts, RobotDriver, WorkspaceError
from bro_console.robot.dvrk import DvrkDriver, DvrkDriverConfig, WorkspaceBox
from bro_console.robot.ros1 import crtk_message, import_rospy
from bro_console.robot.trajectory import JAW_CLOSED_RAD, RetractionTrajectory, plan_retraction_trajectory

CONFIG = DvrkDriverConfig(max_speed_m_s=0.08, max_step_m=0.01, state_timeout_s=0.5, ready_timeout_s=15.0)


@pytest.fixture
def transport(ros_master):
    from bro_console.robot.ros1 import Ros1Transport

    transport = Ros1Transport("PSM1")
    yield transport
    transport.close()


@pytest.fixture
def driver(transport, emulator) -> Iterator[DvrkDriver]:
    yield DvrkDriver(transport, config=CONFIG)


@pytest.fixture(scope="module")
def trajectory() -> RetractionTrajectory:
    return plan_retraction_trajectory(np.array([0.04, 0.01, 0.01]), RetractionPlane((1.0, 0.0), 0.0), DhKinematics(),
                                      n_carry_waypoints=8)


def assert_at_end(driver: DvrkDriver, trajectory: RetractionTrajectory) -> None:
    pose = driver.tool_pose()
    assert np.linalg.norm(pose[:3, 3] - trajectory.positions[-1]) <= CONFIG.position_tolerance_m
    assert np.abs(pose[:3, :3] - trajectory.rotations[-1]).max() < 1e-3
    state = driver.joint_state()
    expected = DhKinematics().wrist_straight_joints(trajectory.positions[-1])
    np.testing.assert_allclose(state.positions, expected, atol=2e-3)
    assert abs(state.jaw_rad - JAW_CLOSED_RAD) < CONFIG.jaw_tolerance_rad


def test_robot_dvrk_driver_is_a_robot_driver(ros_master):
    driver = DvrkDriver.over_ros1("PSM9")
    try:
        assert isinstance(driver, RobotDriver) and driver.transport.arm == "PSM9"
    finally:
        driver.transport.close()


def test_robot_crtk_messages_match_the_crtk_msgs_package():
    assert crtk_message("crtk_msgs/OperatingState")._md5sum == "b1bd4021639d9d9c5fbfff78d6ff3158"
    assert crtk_message("crtk_msgs/StringStamped")._md5sum == "5e3e46086181199270f1ac3a28a5977f"


class Recorder:
    """Counts every message on the arm's command topics."""

    def __init__(self) -> None:
        rospy = import_rospy()
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import JointState

        self.counts = {"move_cp": 0, "jaw/move_jp": 0, "state_command": 0}
        self.move_cp: list[tuple[float, np.ndarray]] = []  # (receive time, position in the arm frame)
        types = {"move_cp": PoseStamped, "jaw/move_jp": JointState,
                 "state_command": crtk_message("crtk_msgs/StringStamped")}
        self.subscribers = [rospy.Subscriber(f"/PSM1/{name}", types[name], self._count(name)) for name in types]

    def _count(self, name: str):
        def callback(msg) -> None:
            self.counts[name] += 1
            if name == "move_cp":
                p = msg.pose.position
                self.move_cp.append((time.monotonic(), np.array([p.x, p.y, p.z])))
        return callback

    def wait_connected(self, timeout_s: float = 5.0) -> None:
        deadline = time.monotonic() + timeout_s
        while any(s.get_num_connections() == 0 for s in self.subscribers):
            assert time.monotonic() < deadline, "recorder never connected"
            time.sleep(0.02)

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.unregister()


def test_robot_dvrk_retraction_ends_where_commanded(driver, trajectory):
    recorder = Recorder()
    try:
        recorder.wait_connected()
        driver.execute_retraction(trajectory)
        assert_at_end(driver, trajectory)
        state = driver.transport.operating_state()
        assert state.state == "ENABLED" and state.is_homed and not state.is_busy
        # the commanded motion respects the speed limit: short increments, paced
        times = np.array([t for t, _ in recorder.move_cp])
        positions = np.array([p for _, p in recorder.move_cp])
        steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
        assert len(steps) > 10 and steps.max() <= CONFIG.max_step_m + 1e-9
        assert steps.sum() / (times[-1] - times[0]) <= CONFIG.max_speed_m_s
    finally:
        recorder.close()


def run_in_thread(action) -> tuple[threading.Thread, dict]:
    outcome: dict = {}

    def target() -> None:
        try:
            action()
        except Exception as error:  # noqa: BLE001 - handed to the test
            outcome["error"], outcome["time"] = error, time.monotonic()

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, outcome


def wait_until_moving(driver: DvrkDriver, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not (driver.transport.operating_state() and driver.transport.operating_state().is_homed
               and driver.transport.jaw_measured_js() and driver.transport.jaw_measured_js().positions[0] > 0.3):
        assert time.monotonic() < deadline, "the arm never started the retraction"
        time.sleep(0.01)


def test_robot_dvrk_emulator_killed_mid_retraction_faults_then_continues(driver, emulator, trajectory):
    thread, outcome = run_in_thread(lambda: driver.execute_retraction(trajectory))
    wait_until_moving(driver)  # the jaw is opening on the way to the grasp
    killed = time.monotonic()
    emulator.kill()
    thread.join(CONFIG.state_timeout_s + 2.0)
    assert not thread.is_alive()
    assert isinstance(outcome.get("error"), DriverFault) and "stale" in str(outcome["error"])
    latency = outcome["time"] - killed
    assert latency < CONFIG.state_timeout_s + 0.5, latency
    # the arm comes back (a restarted dVRK is disabled and not homed): the same command now succeeds
    emulator.start()
    driver.execute_retraction(trajectory)
    assert_at_end(driver, trajectory)


def test_robot_dvrk_without_arm_faults_after_timeout(transport, ros_master):
    config = DvrkDriverConfig(ready_timeout_s=0.5)
    driver = DvrkDriver(transport, config=config)
    start = time.monotonic()
    with pytest.raises(DriverFault, match="is the arm running"):
        driver.release()
    assert time.monotonic() - start < 1.5


def test_robot_dvrk_out_of_workspace_goals_refused_nothing_sent(driver, trajectory):
    recorder = Recorder()
    try:
        recorder.wait_connected()
        outside = trajectory.positions.copy()
        outside[-1] = [0.0, 0.0, 0.2]  # 20 cm above the surface: above the box
        bad = RetractionTrajectory(trajectory.grasp_point, outside, trajectory.rotations, trajectory.jaw_rad,
                                   trajectory.grasp_index, trajectory.plane, trajectory.angle_rad)
        with pytest.raises(WorkspaceError, match="waypoint 10 .* outside the workspace box"):
            driver.execute_retraction(bad)
        # a box that excludes the carry arc: also refused up front
        tight = DvrkDriver(driver.transport, config=DvrkDriverConfig(
            workspace=WorkspaceBox((-0.1, -0.1, 0.0), (0.1, 0.1, 0.03))))
        with pytest.raises(WorkspaceError):
            tight.execute_retraction(trajectory)
        time.sleep(0.5)
        assert recorder.counts == {"move_cp": 0, "jaw/move_jp": 0, "state_command": 0}
        # the recorder does see commands when the driver sends them
        driver.release()
        time.sleep(0.3)
        assert recorder.counts["move_cp"] > 0 and recorder.counts["jaw/move_jp"] == 1
    finally:
        recorder.close()


def test_robot_dvrk_emergency_stop_from_another_thread(driver, trajectory):
    thread, outcome = run_in_thread(lambda: driver.execute_retraction(trajectory))
    wait_until_moving(driver)
    time.sleep(0.3)
    stopped = time.monotonic()
    driver.stop()
    thread.join(1.0)
    assert isinstance(outcome.get("error"), DriverFault) and outcome["time"] - stopped < 0.25
    time.sleep(0.3)
    held = driver.tool_pose()[:3, 3]
    time.sleep(0.3)
    assert np.linalg.norm(driver.tool_pose()[:3, 3] - held) < 1e-4  # the arm holds still
    with pytest.raises(DriverFault, match="emergency stop"):
        driver.execute_retraction(trajectory)
    driver.clear_stop()
    driver.execute_retraction(trajectory)
    assert_at_end(driver, trajectory)


def test_robot_dvrk_cannot_cut_and_reports_the_operators_cut(driver):
    points = np.array([[0.01, 0.0, 0.005], [0.012, 0.002, 0.005]])
    assert isinstance(driver, OperatorCuts)  # the loop asks the operator at its cut gate
    with pytest.raises(DriverFault, match="cannot cut autonomously"):
        driver.execute_incision(points)
    report = driver.operator_incision(points, True, 1.5)
    assert report.performed and report.performed_by == "operator" and report.seconds == 1.5
    np.testing.assert_array_equal(report.points, points)
    assert not driver.operator_incision(points, False, 0.1).performed
    driver.stop()  # an e-stopped arm takes no report
    with pytest.raises(DriverFault, match="emergency stop"):
        driver.operator_incision(points, True, 0.1)
    driver.clear_stop()
    with pytest.raises(ValueError, match="points must"):
        driver.operator_incision(np.zeros((0, 3)), True, 0.1)