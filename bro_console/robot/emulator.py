"""An emulated dVRK PSM: the arm's CRTK behaviour on the PSM kinematics, without hardware.

:class:`EmulatedPsm` is the arm (thread-safe; commands may arrive on any thread, :meth:`EmulatedPsm.step`
advances time): CRTK states DISABLED -> ``enable`` -> ENABLED, ``home`` moves the joints to the home
configuration at a bounded joint speed, ``move_cp`` is followed along a straight Cartesian line (slerped
orientation) at a bounded speed, with the joints solved by warm-started IK at every tick; the arm is busy
while it moves. Goals that are unreachable within the joint limits, or sent while disabled or not homed,
are ignored (as the dVRK does). :func:`run_emulator` serves it on the CRTK topics of a ROS 1 master.
All poses are in the arm base frame (the RCM frame of the PSM model).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from bro_console.robot.ik import SerialKinematics, rotation_angle
from bro_console.robot.psm_model import JAW_LIMITS_RAD

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EmulatorConfig:
    """Motion limits of the emulated arm.

    Attributes:
        max_speed_m_s: tool-tip speed along a ``move_cp`` line.
        max_angular_speed_rad_s: tool-tip rotation speed along a ``move_cp`` line.
        jaw_speed_rad_s: jaw opening/closing speed.
        joint_speed: homing speed per joint (rad/s, m/s for the insertion).
        home_joints: (6,) joint configuration after ``home``.
    """

    max_speed_m_s: float = 0.05
    max_angular_speed_rad_s: float = 1.0
    jaw_speed_rad_s: float = 2.0
    joint_speed: tuple[float, ...] = (1.0, 1.0, 0.1, 2.0, 2.0, 2.0)
    home_joints: tuple[float, ...] = (0.0, 0.0, 0.12, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class EmulatorSnapshot:
    """State of the emulated arm at one instant (poses (4, 4) in the arm base frame)."""

    measured_cp: np.ndarray
    setpoint_cp: np.ndarray
    measured_js: np.ndarray
    jaw_rad: float
    state: str
    is_homed: bool
    is_busy: bool


class EmulatedPsm:
    """The emulated arm. ``kinematics`` must have the arm base frame as its scene frame."""

    def __init__(self, kinematics: SerialKinematics, config: EmulatorConfig = EmulatorConfig(),
                 initial_joints: np.ndarray | None = None) -> None:
        self.kinematics = kinematics
        self.config = config
        self._lock = threading.Lock()
        self._q = kinematics.limits.check(np.asarray(config.home_joints if initial_joints is None
                                                     else initial_joints, dtype=np.float64))
        self._pose = kinematics.forward(self._q)
        self._setpoint = self._pose.copy()
        self._jaw = 0.0
        self._jaw_goal = 0.0
        self._state = "DISABLED"
        self._homed = False
        self._homing = False
        self._line: tuple[np.ndarray, np.ndarray, Slerp, float] | None = None  # start, goal, slerp, duration
        self._line_time = 0.0

    def state_command(self, command: str) -> None:
        """Handle a CRTK ``state_command`` (``enable``, ``disable``, ``home``; others are ignored)."""
        with self._lock:
            if command == "enable":
                self._state = "ENABLED"
            elif command == "disable":
                self._state, self._line, self._homing = "DISABLED", None, False
            elif command == "home" and self._state == "ENABLED":
                self._line, self._homing = None, True
            else:
                log.warning("ignoring state_command %r in state %s", command, self._state)

    def move_cp(self, goal: np.ndarray) -> bool:
        """Start a straight-line move to ``goal`` ((4, 4), arm frame); False (ignored) if not possible."""
        with self._lock:
            if self._state != "ENABLED" or not self._homed or self._homing:
                log.warning("ignoring move_cp: arm is %s, homed=%s", self._state, self._homed)
                return False
            q_start = self._q.copy()
        solution = self.kinematics.inverse(goal, q_start, restarts=2, max_iterations=50,
                                           position_tolerance_m=1e-5, rotation_tolerance_rad=1e-4)
        if not solution.converged:
            log.warning("ignoring move_cp: goal unreachable (%.4f m, %.4f rad off)",
                        solution.position_error_m, solution.rotation_error_rad)
            return False
        with self._lock:
            start = self._setpoint.copy()
            distance = float(np.linalg.norm(goal[:3, 3] - start[:3, 3]))
            angle = rotation_angle(goal[:3, :3] @ start[:3, :3].T)
            duration = max(distance / self.config.max_speed_m_s, angle / self.config.max_angular_speed_rad_s, 1e-6)
            slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([start[:3, :3], goal[:3, :3]])))
            self._line, self._line_time = (start, goal.copy(), slerp, duration), 0.0
        return True

    def jaw_move_jp(self, angle_rad: float) -> None:
        """Set the jaw goal (clamped into the jaw limits)."""
        with self._lock:
            self._jaw_goal = float(np.clip(angle_rad, *JAW_LIMITS_RAD))

    def step(self, dt_s: float) -> EmulatorSnapshot:
        """Advance the arm by ``dt_s`` seconds and return its new state."""
        with self._lock:
            jaw_step = self.config.jaw_speed_rad_s * dt_s
            self._jaw += float(np.clip(self._jaw_goal - self._jaw, -jaw_step, jaw_step))
            if self._homing:
                self._step_homing(dt_s)
            elif self._line is not None:
                self._step_line(dt_s)
            return EmulatorSnapshot(self._pose.copy(), self._setpoint.copy(), self._q.copy(), self._jaw,
                                    self._state, self._homed, self._homing or self._line is not None)

    def _step_homing(self, dt_s: float) -> None:
        home = np.asarray(self.config.home_joints)
        limit = np.asarray(self.config.joint_speed) * dt_s
        self._q = self._q + np.clip(home - self._q, -limit, limit)
        self._pose = self.kinematics.forward(self._q)
        self._setpoint = self._pose.copy()
        if np.allclose(self._q, home, atol=1e-12):
            self._homing, self._homed = False, True

    def _step_line(self, dt_s: float) -> None:
        assert self._line is not None
        start, goal, slerp, duration = self._line
        self._line_time = min(self._line_time + dt_s, duration)
        s = self._line_time / duration
        setpoint = np.eye(4)
        setpoint[:3, :3] = slerp([s]).as_matrix()[0]
        setpoint[:3, 3] = (1.0 - s) * start[:3, 3] + s * goal[:3, 3]
        solution = self.kinematics.inverse(setpoint, self._q, restarts=0, max_iterations=20,
                                           position_tolerance_m=1e-7, rotation_tolerance_rad=1e-6)
        self._q, self._setpoint = solution.q, setpoint
        self._pose = self.kinematics.forward(self._q)
        if s >= 1.0:
            self._line = None


def run_emulator(arm: str = "PSM1", *, rate_hz: float = 100.0, config: EmulatorConfig = EmulatorConfig(),
                 stop: threading.Event | None = None, on_ready: Callable[[], None] | None = None) -> None:
    """Serve an :class:`EmulatedPsm` on ``/<arm>/...`` CRTK topics until ``stop`` is set or ROS shuts down.

    Publishes measured_cp, setpoint_cp, measured_js, setpoint_js and jaw/measured_js at ``rate_hz`` and
    operating_state (latched) on every change and at 10 Hz. Needs ROS_MASTER_URI to point at a master.
    ``on_ready`` is called once the node and its topics are registered.
    """
    from bro_console.robot.dh_kinematics import DhKinematics
    from bro_console.robot.ros1 import Ros1ArmEndpoint, ensure_node, import_rospy

    rospy = import_rospy()
    ensure_node(f"{arm.strip('/')}_emulator", anonymous=False)
    psm = EmulatedPsm(DhKinematics(scene_from_base=np.eye(4)), config)
    endpoint = Ros1ArmEndpoint(arm, on_move_cp=psm.move_cp, on_jaw_move_jp=psm.jaw_move_jp,
                               on_state_command=psm.state_command)
    stop = stop or threading.Event()
    if on_ready is not None:
        on_ready()
    period = 1.0 / rate_hz
    last_state: tuple[str, bool, bool] | None = None
    next_tick = last_state_time = time.monotonic()
    try:
        while not stop.is_set() and not rospy.is_shutdown():
            snap = psm.step(period)
            endpoint.publish_state(measured_cp=snap.measured_cp, setpoint_cp=snap.setpoint_cp,
                                   joint_names=psm.kinematics.joint_names, measured_js=snap.measured_js,
                                   setpoint_js=snap.measured_js, jaw_rad=snap.jaw_rad)
            state = (snap.state, snap.is_homed, snap.is_busy)
            now = time.monotonic()
            if state != last_state or now - last_state_time >= 0.1:
                endpoint.publish_operating_state(snap.state, is_homed=snap.is_homed, is_busy=snap.is_busy)
                last_state, last_state_time = state, now
            next_tick += period
            stop.wait(max(0.0, next_tick - time.monotonic()))
    finally:
        endpoint.close()
