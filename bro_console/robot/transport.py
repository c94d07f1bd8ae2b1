"""The CRTK transport interface: what a dVRK arm publishes and accepts, independent of ROS 1 / ROS 2.

A transport moves CRTK messages and nothing else: it keeps the latest state message of each kind with the
time it arrived and sends commands. All poses are in the arm's base frame (the frame of the arm's
``measured_cp``), (4, 4) float64 homogeneous transforms in metres; the driver does the scene <-> arm
conversion, the timing and the safety checks. :mod:`bro_console.robot.ros1` implements it with rospy; a
ROS 2 / ``crtk.ral`` transport only has to implement :class:`CrtkTransport`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

CRTK_STATES = ("DISABLED", "ENABLED", "PAUSED", "FAULT")
"""Operating states defined by CRTK."""


@dataclass(frozen=True)
class TimedPose:
    """A pose message as received.

    Attributes:
        pose: (4, 4) float64, metres, tool frame -> arm base frame.
        stamp_s: the message header's time in seconds (0.0 = the arm flags the data invalid).
        received_s: ``time.monotonic()`` when it arrived.
    """

    pose: np.ndarray
    stamp_s: float
    received_s: float


@dataclass(frozen=True)
class TimedJoints:
    """A joint-state message as received.

    Attributes:
        names: joint names.
        positions: (n,) float64, rad or m.
        stamp_s: header time in seconds (0.0 = invalid).
        received_s: ``time.monotonic()`` when it arrived.
    """

    names: tuple[str, ...]
    positions: np.ndarray
    stamp_s: float
    received_s: float


@dataclass(frozen=True)
class OperatingState:
    """A CRTK operating state as received (``state`` is one of :data:`CRTK_STATES`)."""

    state: str
    is_homed: bool
    is_busy: bool
    received_s: float


@runtime_checkable
class CrtkTransport(Protocol):
    """Client side of one CRTK arm (e.g. ``/PSM1``). Methods never block longer than a send."""

    arm: str

    def measured_cp(self) -> TimedPose | None:
        """Latest ``measured_cp`` or ``None`` if none arrived yet."""
        ...

    def measured_js(self) -> TimedJoints | None:
        """Latest ``measured_js``."""
        ...

    def jaw_measured_js(self) -> TimedJoints | None:
        """Latest ``jaw/measured_js``."""
        ...

    def operating_state(self) -> OperatingState | None:
        """Latest ``operating_state``; ``None`` if none arrived yet or it predates an outage of measured_cp."""
        ...

    def commands_connected(self) -> bool:
        """True once the arm subscribes to every command topic (a command sent earlier may be lost)."""
        ...

    def move_cp(self, pose: np.ndarray) -> None:
        """Send an interpolated Cartesian goal ((4, 4), arm base frame) on ``move_cp``."""
        ...

    def jaw_move_jp(self, angle_rad: float) -> None:
        """Send a jaw goal on ``jaw/move_jp``."""
        ...

    def state_command(self, command: str) -> None:
        """Send ``enable``, ``home`` or ``disable`` on ``state_command``."""
        ...

    def close(self) -> None:
        """Unregister every publisher and subscriber."""
        ...


class LatestStates:
    """The newest state message of each kind, as a transport keeps them (any thread may write or read).

    The cached operating state must not outlive the arm: when ``measured_cp`` resumes after a gap of more
    than ``outage_s``, a state received before the gap is dropped (the arm may have restarted disabled),
    so the driver waits for the arm's new state instead of trusting the old one.
    """

    def __init__(self, outage_s: float = 0.5) -> None:
        self.outage_s = outage_s
        self._lock = threading.Lock()
        self._pose: TimedPose | None = None
        self._joints: dict[str, TimedJoints] = {}
        self._state: OperatingState | None = None

    def put_measured_cp(self, pose: TimedPose) -> None:
        with self._lock:
            previous, state = self._pose, self._state
            if previous is not None and pose.received_s - previous.received_s > self.outage_s and state is not None \
                    and state.received_s < previous.received_s + self.outage_s / 2:
                self._state = None
            self._pose = pose

    def put_joints(self, topic: str, joints: TimedJoints) -> None:
        """Keep ``joints`` as the newest of ``topic`` (``measured_js`` or ``jaw/measured_js``)."""
        with self._lock:
            self._joints[topic] = joints

    def put_operating_state(self, state: OperatingState) -> None:
        with self._lock:
            self._state = state

    def measured_cp(self) -> TimedPose | None:
        with self._lock:
            return self._pose

    def joints(self, topic: str) -> TimedJoints | None:
        with self._lock:
            return self._joints.get(topic)

    def operating_state(self) -> OperatingState | None:
        with self._lock:
            return self._state


class CachedStateReads:
    """The read side of :class:`CrtkTransport` over a :class:`LatestStates` kept in ``self._latest``."""

    _latest: LatestStates

    def measured_cp(self) -> TimedPose | None:
        return self._latest.measured_cp()

    def measured_js(self) -> TimedJoints | None:
        return self._latest.joints("measured_js")

    def jaw_measured_js(self) -> TimedJoints | None:
        return self._latest.joints("jaw/measured_js")

    def operating_state(self) -> OperatingState | None:
        return self._latest.operating_state()


def pose_to_xyz_quat(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4, 4) pose -> position (3,) and quaternion (4,) in (x, y, z, w) order (ROS convention)."""
    return pose[:3, 3].copy(), Rotation.from_matrix(pose[:3, :3]).as_quat()


def xyz_quat_to_pose(position: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """Position (3,) and (x, y, z, w) quaternion -> (4, 4) pose."""
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    pose[:3, 3] = position
    return pose


TransportFactory = Callable[[str], CrtkTransport]
"""Makes the CRTK transport of an arm from its name (``"PSM1"``): what the dVRK loops take as a parameter."""


def ros1_transport(arm: str) -> CrtkTransport:
    """The ROS 1 transport of ``/<arm>/`` (ROS_MASTER_URI from the environment): the default factory."""
    from bro_console.robot.ros1 import Ros1Transport

    return Ros1Transport(arm)
