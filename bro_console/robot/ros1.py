"""ROS 1 (rospy) implementation of the CRTK transport, and the arm-side endpoint used by the emulator.

rospy comes from Debian (``python3-rospy``, ``python3-rosmaster``, ``python3-geometry-msgs``,
``python3-sensor-msgs``, ``python3-std-msgs``) and lives in ``/usr/lib/python3/dist-packages``, which is
appended (not prepended) to ``sys.path`` so the venv's own packages win.

crtk_msgs is not packaged by Debian. Its two messages used here (``crtk_msgs/OperatingState``:
header, state, is_homed, is_busy; ``crtk_msgs/StringStamped``: header, string) are generated at run
time with ``genpy.dynamic`` from the same field definitions as the crtk_msgs package, so their md5sums
(b1bd4021..., 5e3e4608...) equal the real package's and a real dVRK console accepts them.

rospy allows one node per process: :func:`ensure_node` initialises it once and every transport in the
process shares it (each transport registers its own publishers and subscribers and removes them in
``close``).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from bro_console.robot.transport import (
    CachedStateReads,
    LatestStates,
    OperatingState,
    TimedJoints,
    TimedPose,
    pose_to_xyz_quat,
    xyz_quat_to_pose,
)

DEBIAN_DIST_PACKAGES = "/usr/lib/python3/dist-packages"
_HEADER_DEFINITION = "uint32 seq\ntime stamp\nstring frame_id\n"
_CRTK_DEFINITIONS = {
    "crtk_msgs/OperatingState": "std_msgs/Header header\nstring state\nbool is_homed\nbool is_busy\n",
    "crtk_msgs/StringStamped": "std_msgs/Header header\nstring string\n",
}
_node_lock = threading.Lock()
_crtk_classes: dict[str, type] = {}


def import_rospy() -> Any:
    """Import rospy, appending Debian's dist-packages to ``sys.path`` if needed."""
    if DEBIAN_DIST_PACKAGES not in sys.path:
        sys.path.append(DEBIAN_DIST_PACKAGES)
    try:
        import rospy
    except ImportError as error:
        raise RuntimeError("rospy is not available: install python3-rospy python3-rosmaster "
                           "python3-geometry-msgs python3-sensor-msgs python3-std-msgs (Debian)") from error
    return rospy


def ensure_node(name: str = "bro_console", *, anonymous: bool = True) -> str:
    """Initialise this process's rospy node once (later calls return the existing node's name).

    Signals are left to the caller (``disable_signals=True``), so a host program or pytest keeps Ctrl-C.

    Raises:
        RuntimeError: no master answers at ``ROS_MASTER_URI``.
    """
    rospy = import_rospy()
    import rosgraph

    with _node_lock:
        if not rospy.core.is_initialized():
            if not rosgraph.is_master_online():
                raise RuntimeError(f"no ROS master answers at ROS_MASTER_URI={rosgraph.get_master_uri()} "
                                   "(start one with `rosmaster --core`)")
            rospy.init_node(name, anonymous=anonymous, disable_signals=True)
    return rospy.get_name()


def crtk_message(type_name: str) -> type:
    """The genpy class of ``crtk_msgs/OperatingState`` or ``crtk_msgs/StringStamped``."""
    if type_name not in _CRTK_DEFINITIONS:
        raise ValueError(f"type_name must be one of {sorted(_CRTK_DEFINITIONS)}, got {type_name!r}")
    with _node_lock:
        if type_name not in _crtk_classes:
            import_rospy()
            import genpy.dynamic

            text = f"{_CRTK_DEFINITIONS[type_name]}{'=' * 80}\nMSG: std_msgs/Header\n{_HEADER_DEFINITION}"
            _crtk_classes[type_name] = genpy.dynamic.generate_dynamic(type_name, text)[type_name]
    return _crtk_classes[type_name]


def _stamp_s(msg: Any) -> float:
    return float(msg.header.stamp.to_sec())


def _fill_pose(msg: Any, pose: np.ndarray) -> Any:
    position, quaternion = pose_to_xyz_quat(pose)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = map(float, position)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = map(float, quaternion)
    return msg


def _pose_from_msg(msg: Any) -> np.ndarray:
    p, o = msg.pose.position, msg.pose.orientation
    return xyz_quat_to_pose(np.array([p.x, p.y, p.z]), np.array([o.x, o.y, o.z, o.w]))


class Ros1Transport(CachedStateReads):
    """CRTK client of one arm over rospy (see :class:`bro_console.robot.transport.CrtkTransport`).

    The latest messages are kept in a :class:`~bro_console.robot.transport.LatestStates` (an operating state
    from before an outage of ``measured_cp`` is dropped).

    Args:
        arm: the arm's namespace, e.g. ``"PSM1"``.
        node_name: name of this process's node if it is not initialised yet.
        outage_s: a ``measured_cp`` gap longer than this counts as an outage.
    """

    def __init__(self, arm: str = "PSM1", *, node_name: str = "bro_console", outage_s: float = 0.5) -> None:
        if not arm or "/" in arm.strip("/"):
            raise ValueError(f"arm must be a plain namespace such as 'PSM1', got {arm!r}")
        self.arm = arm.strip("/")
        rospy = import_rospy()
        ensure_node(node_name)
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import JointState

        self._rospy = rospy
        self._pose_type, self._joint_type = PoseStamped, JointState
        self._string_type = crtk_message("crtk_msgs/StringStamped")
        self._latest = LatestStates(outage_s)
        ns = f"/{self.arm}/"
        self._subscribers = [
            rospy.Subscriber(ns + "measured_cp", PoseStamped, self._on_measured_cp),
            rospy.Subscriber(ns + "measured_js", JointState, self._on_joints("measured_js")),
            rospy.Subscriber(ns + "jaw/measured_js", JointState, self._on_joints("jaw/measured_js")),
            rospy.Subscriber(ns + "operating_state", crtk_message("crtk_msgs/OperatingState"), self._on_state),
        ]
        self._move_cp = rospy.Publisher(ns + "move_cp", PoseStamped, queue_size=10)
        self._jaw_move_jp = rospy.Publisher(ns + "jaw/move_jp", JointState, queue_size=10)
        self._state_command = rospy.Publisher(ns + "state_command", self._string_type, queue_size=10)

    def _on_measured_cp(self, msg: Any) -> None:
        self._latest.put_measured_cp(TimedPose(_pose_from_msg(msg), _stamp_s(msg), time.monotonic()))

    def _on_joints(self, topic: str) -> Callable[[Any], None]:
        def callback(msg: Any) -> None:
            self._latest.put_joints(topic, TimedJoints(tuple(msg.name), np.asarray(msg.position, dtype=np.float64),
                                                       _stamp_s(msg), time.monotonic()))
        return callback

    def _on_state(self, msg: Any) -> None:
        self._latest.put_operating_state(OperatingState(str(msg.state), bool(msg.is_homed), bool(msg.is_busy),
                                                        time.monotonic()))

    def commands_connected(self) -> bool:
        return all(p.get_num_connections() > 0 for p in (self._move_cp, self._jaw_move_jp, self._state_command))

    def move_cp(self, pose: np.ndarray) -> None:
        msg = _fill_pose(self._pose_type(), pose)
        msg.header.stamp = self._rospy.Time.now()
        self._move_cp.publish(msg)

    def jaw_move_jp(self, angle_rad: float) -> None:
        msg = self._joint_type()
        msg.header.stamp = self._rospy.Time.now()
        msg.name, msg.position = ["jaw"], [float(angle_rad)]
        self._jaw_move_jp.publish(msg)

    def state_command(self, command: str) -> None:
        msg = self._string_type()
        msg.header.stamp = self._rospy.Time.now()
        msg.string = command
        self._state_command.publish(msg)

    def close(self) -> None:
        for handle in (*self._subscribers, self._move_cp, self._jaw_move_jp, self._state_command):
            handle.unregister()


class Ros1ArmEndpoint:
    """Arm side of the CRTK topics of one arm (what a dVRK console publishes), for the emulator.

    Commands arrive on rospy threads and are handed to the callbacks; :meth:`publish_state` publishes one
    round of state messages.

    Args:
        arm: namespace, e.g. ``"PSM1"``.
        on_move_cp: called with a (4, 4) goal pose in the arm base frame.
        on_jaw_move_jp: called with the jaw goal angle (rad).
        on_state_command: called with the command string.
    """

    def __init__(self, arm: str, *, on_move_cp: Callable[[np.ndarray], object],
                 on_jaw_move_jp: Callable[[float], None], on_state_command: Callable[[str], None]) -> None:
        rospy = import_rospy()
        from geometry_msgs.msg import PoseStamped
        from sensor_msgs.msg import JointState

        self._rospy = rospy
        self._pose_type, self._joint_type = PoseStamped, JointState
        self._state_type = crtk_message("crtk_msgs/OperatingState")
        ns = f"/{arm.strip('/')}/"
        self._publishers = {
            name: rospy.Publisher(ns + name, PoseStamped, queue_size=1) for name in ("measured_cp", "setpoint_cp")
        }
        for name in ("measured_js", "setpoint_js", "jaw/measured_js"):
            self._publishers[name] = rospy.Publisher(ns + name, JointState, queue_size=1)
        self._publishers["operating_state"] = rospy.Publisher(ns + "operating_state", self._state_type,
                                                              queue_size=1, latch=True)

        def jaw(msg: Any) -> None:
            if len(msg.position) == 1:
                on_jaw_move_jp(float(msg.position[0]))

        self._subscribers = [
            rospy.Subscriber(ns + "move_cp", PoseStamped, lambda msg: on_move_cp(_pose_from_msg(msg))),
            rospy.Subscriber(ns + "jaw/move_jp", JointState, jaw),
            rospy.Subscriber(ns + "state_command", crtk_message("crtk_msgs/StringStamped"),
                             lambda msg: on_state_command(str(msg.string))),
        ]

    def publish_state(self, *, measured_cp: np.ndarray, setpoint_cp: np.ndarray, joint_names: tuple[str, ...],
                      measured_js: np.ndarray, setpoint_js: np.ndarray, jaw_rad: float) -> None:
        """Publish the pose ((4, 4) arm base frame), joint and jaw state, all with the same stamp."""
        stamp = self._rospy.Time.now()
        for name, pose in (("measured_cp", measured_cp), ("setpoint_cp", setpoint_cp)):
            msg = _fill_pose(self._pose_type(), pose)
            msg.header.stamp = stamp
            self._publishers[name].publish(msg)
        for name, names, values in (("measured_js", joint_names, measured_js),
                                    ("setpoint_js", joint_names, setpoint_js), ("jaw/measured_js", ("jaw",),
                                                                                 np.array([jaw_rad]))):
            msg = self._joint_type()
            msg.header.stamp = stamp
            msg.name, msg.position = list(names), [float(v) for v in values]
            self._publishers[name].publish(msg)

    def publish_operating_state(self, state: str, *, is_homed: bool, is_busy: bool) -> None:
        """Publish (latched) the CRTK operating state."""
        msg = self._state_type()
        msg.header.stamp = self._rospy.Time.now()
        msg.state, msg.is_homed, msg.is_busy = state, is_homed, is_busy
        self._publishers["operating_state"].publish(msg)

    def close(self) -> None:
        """Unregister every publisher and subscriber."""
        for handle in (*self._subscribers, *self._publishers.values()):
            handle.unregister()
