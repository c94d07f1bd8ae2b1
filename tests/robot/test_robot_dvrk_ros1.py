"""DvrkDriver over the ROS 1 transport, against the emulated PSM as a child process on a real ROS master: the
CRTK messages on the wire, a motion seen on the arm's topics, a killed and restarted arm process, no arm at
all. The driver's logic (limits, faults, the stop, the operator hand-off) is tested without ROS over the
in-memory transport: test_robot_dvrk.py."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from test_robot_dvrk import CONFIG, assert_at_end, check_arm_lost_mid_retraction, trajectory  # noqa: F401
from waits import wait_until

from bro_console.robot.driver import DriverFault, RobotDriver
from bro_console.robot.dvrk import DvrkDriver, DvrkDriverConfig
from bro_console.robot.ros1 import crtk_message, import_rospy


@pytest.fixture
def transport(ros_master):
    from bro_console.robot.ros1 import Ros1Transport

    transport = Ros1Transport("PSM1")
    yield transport
    transport.close()


@pytest.fixture
def driver(transport, emulator) -> Iterator[DvrkDriver]:
    yield DvrkDriver(transport, config=CONFIG)


def test_robot_dvrk_driver_is_a_robot_driver(ros_master):
    driver = DvrkDriver.over_ros1("PSM9")
    try:
        assert isinstance(driver, RobotDriver) and driver.transport.arm == "PSM9"
    finally:
        driver.transport.close()


def test_robot_crtk_messages_match_the_crtk_msgs_package():
    """The MD5 rospy puts in a topic's connection header for our generated classes equals the crtk_msgs
    package's (a real dVRK node refuses a connection whose MD5 differs)."""
    rospy = import_rospy()
    for name, md5 in (("crtk_msgs/OperatingState", "b1bd4021639d9d9c5fbfff78d6ff3158"),
                      ("crtk_msgs/StringStamped", "5e3e46086181199270f1ac3a28a5977f")):
        topic = rospy.topics.Topic("/bro_console_md5_check", crtk_message(name), rospy.topics.Registration.PUB)
        assert (topic.type, topic.md5sum) == (name, md5)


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
        wait_until(lambda: all(s.get_num_connections() > 0 for s in self.subscribers), timeout_s,
                   "the recorder to connect to the command topics")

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


def test_robot_dvrk_emulator_killed_mid_retraction_faults_then_continues(driver, emulator, trajectory):
    check_arm_lost_mid_retraction(driver, trajectory, emulator.kill, emulator.start)  # the process, killed


def test_robot_dvrk_without_arm_faults_after_timeout(transport, ros_master):
    config = DvrkDriverConfig(ready_timeout_s=0.5)
    driver = DvrkDriver(transport, config=config)
    start = time.monotonic()
    with pytest.raises(DriverFault, match="is the arm running"):
        driver.release()
    assert time.monotonic() - start < 1.5
