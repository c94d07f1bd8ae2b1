"""DvrkDriver's logic over the in-memory CRTK transport (no ROS): motion and its limits, faults, timeouts,
the emergency stop and the operator hand-off. The same driver over ROS 1 and a real master:
test_robot_dvrk_ros1.py."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from waits import wait_until

from bro_console.core.retraction import RetractionPlane
from bro_console.robot.dh_kinematics import DhKinematics
from bro_console.robot.driver import DriverFault, OperatorCuts, WorkspaceError
from bro_console.robot.dvrk import DvrkDriver, DvrkDriverConfig, WorkspaceBox
from bro_console.robot.emulator import EmulatorConfig
from bro_console.robot.memory_transport import InMemoryTransport
from bro_console.robot.transport import CrtkTransport, LatestStates, OperatingState, TimedPose
from bro_console.robot.trajectory import JAW_CLOSED_RAD, RetractionTrajectory, plan_retraction_trajectory

CONFIG = DvrkDriverConfig(max_speed_m_s=0.08, max_step_m=0.01, state_timeout_s=0.5, ready_timeout_s=15.0)
ARM = EmulatorConfig(max_speed_m_s=0.1)  # as the ROS tests run the emulator (--max-speed 0.1)


@pytest.fixture
def transport():
    transport = InMemoryTransport("PSM1", config=ARM)
    yield transport
    transport.close()


@pytest.fixture
def driver(transport) -> DvrkDriver:
    return DvrkDriver(transport, config=CONFIG)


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
    """Wait until the arm is homed and its jaw opening on the way to the grasp."""
    def moving() -> bool:
        state, jaw = driver.transport.operating_state(), driver.transport.jaw_measured_js()
        return bool(state and state.is_homed and jaw and jaw.positions[0] > 0.3)

    wait_until(moving, timeout_s, "the arm to start the retraction")


def test_robot_in_memory_transport_is_a_crtk_transport(transport):
    assert isinstance(transport, CrtkTransport) and transport.arm == "PSM1"
    state = wait_until(transport.operating_state, 5.0, "the arm's first state")
    assert (state.state, state.is_homed) == ("DISABLED", False)  # a fresh arm, as a dVRK console starts
    with pytest.raises(ValueError, match="shape"):
        transport.move_cp(np.eye(3))
    with pytest.raises(ValueError, match="rate_hz"):
        InMemoryTransport(rate_hz=0.0, start=False)


def test_robot_latest_states_drop_an_operating_state_from_before_an_outage():
    latest = LatestStates(outage_s=0.5)
    latest.put_measured_cp(TimedPose(np.eye(4), 1.0, received_s=10.0))
    latest.put_operating_state(OperatingState("ENABLED", True, False, received_s=10.0))
    latest.put_measured_cp(TimedPose(np.eye(4), 1.0, received_s=10.4))  # no gap: the state stands
    assert latest.operating_state() is not None
    latest.put_measured_cp(TimedPose(np.eye(4), 1.0, received_s=11.0))  # a 0.6 s gap: the arm may have restarted
    assert latest.operating_state() is None and latest.measured_cp().received_s == 11.0
    latest.put_operating_state(OperatingState("DISABLED", False, False, received_s=11.01))
    latest.put_measured_cp(TimedPose(np.eye(4), 1.0, received_s=11.02))
    assert latest.operating_state().state == "DISABLED"  # the restarted arm's own state stands


def test_robot_dvrk_retraction_ends_where_commanded(driver, transport, trajectory):
    driver.execute_retraction(trajectory)
    assert_at_end(driver, trajectory)
    state = transport.operating_state()
    assert state.state == "ENABLED" and state.is_homed and not state.is_busy
    assert [c.value for c in transport.sent if c.kind == "state_command"] == ["enable", "home"]
    # the commanded motion respects the speed limit: short increments, paced
    moves = [c for c in transport.sent if c.kind == "move_cp"]
    times = np.array([c.sent_s for c in moves])
    positions = np.array([c.pose[:3, 3] for c in moves])
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert len(steps) > 10 and steps.max() <= CONFIG.max_step_m + 1e-9
    assert steps.sum() / (times[-1] - times[0]) <= CONFIG.max_speed_m_s
    assert all(c.delivered for c in transport.sent)


def check_arm_lost_mid_retraction(driver: DvrkDriver, trajectory: RetractionTrajectory, kill, restart) -> None:
    """``kill`` the arm while the driver carries out ``trajectory``: a stale-state fault within the timeout;
    after ``restart`` (a restarted dVRK is disabled and not homed) the same command succeeds."""
    thread, outcome = run_in_thread(lambda: driver.execute_retraction(trajectory))
    wait_until_moving(driver)  # the jaw is opening on the way to the grasp
    killed = time.monotonic()
    kill()
    thread.join(CONFIG.state_timeout_s + 2.0)
    assert not thread.is_alive()
    assert isinstance(outcome.get("error"), DriverFault) and "stale" in str(outcome["error"])
    latency = outcome["time"] - killed
    assert latency < CONFIG.state_timeout_s + 0.5, latency
    restart()
    driver.execute_retraction(trajectory)
    assert_at_end(driver, trajectory)


def test_robot_dvrk_arm_lost_mid_retraction_faults_then_continues(driver, transport, trajectory):
    before: list[int] = []

    def restart() -> None:
        before.append(len(transport.sent))
        transport.start_arm()

    check_arm_lost_mid_retraction(driver, trajectory, transport.kill_arm, restart)
    after = {c.value for c in transport.sent[before[0]:] if c.kind == "state_command"}
    assert after == {"enable", "home"}  # the fresh arm was enabled and homed again


def test_robot_dvrk_without_arm_faults_after_timeout():
    transport = InMemoryTransport(start=False)
    driver = DvrkDriver(transport, config=DvrkDriverConfig(ready_timeout_s=0.5))
    start = time.monotonic()
    with pytest.raises(DriverFault, match="is the arm running"):
        driver.release()
    assert time.monotonic() - start < 1.5
    assert transport.sent == ()  # nothing was sent to an arm that never answered


def test_robot_dvrk_out_of_workspace_goals_refused_nothing_sent(driver, transport, trajectory):
    outside = trajectory.positions.copy()
    outside[-1] = [0.0, 0.0, 0.2]  # 20 cm above the surface: above the box
    bad = RetractionTrajectory(trajectory.grasp_point, outside, trajectory.rotations, trajectory.jaw_rad,
                               trajectory.grasp_index, trajectory.plane, trajectory.angle_rad)
    with pytest.raises(WorkspaceError, match="waypoint 10 .* outside the workspace box"):
        driver.execute_retraction(bad)
    # a box that excludes the carry arc: also refused up front
    tight = DvrkDriver(transport, config=DvrkDriverConfig(workspace=WorkspaceBox((-0.1, -0.1, 0.0), (0.1, 0.1, 0.03))))
    with pytest.raises(WorkspaceError):
        tight.execute_retraction(trajectory)
    assert transport.sent == ()
    driver.release()  # the transport does record commands when the driver sends them
    kinds = [c.kind for c in transport.sent]
    assert kinds.count("move_cp") > 0 and kinds.count("jaw/move_jp") == 1


def test_robot_dvrk_emergency_stop_from_another_thread(driver, transport, trajectory):
    thread, outcome = run_in_thread(lambda: driver.execute_retraction(trajectory))
    wait_until_moving(driver)
    wait_until(lambda: len([c for c in transport.sent if c.kind == "move_cp"]) >= 3, 15.0, "the arm moving")
    stopped = time.monotonic()
    driver.stop()
    thread.join(1.0)
    assert isinstance(outcome.get("error"), DriverFault) and outcome["time"] - stopped < 0.25
    sent = len(transport.sent)
    wait_until(lambda: not transport.operating_state().is_busy, 5.0, "the arm to settle at the hold")
    held, ticks = driver.tool_pose()[:3, 3], transport.ticks
    wait_until(lambda: transport.ticks >= ticks + 30, 10.0, "30 more ticks of the arm")
    assert np.linalg.norm(driver.tool_pose()[:3, 3] - held) < 1e-4  # the arm holds still
    assert len(transport.sent) == sent  # and nothing more was sent after the stop's hold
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