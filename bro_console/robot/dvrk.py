"""DvrkDriver: the :class:`~bro_console.robot.driver.RobotDriver` of a real (or emulated) dVRK PSM over CRTK.

Safety lives here, where commands are sent, so no caller can bypass it:

- every ``move_cp`` goal is checked against a workspace box in the scene frame; a trajectory with any
  waypoint outside it is refused before anything is sent (:class:`~bro_console.robot.driver.WorkspaceError`);
- motion is sent as ``move_cp`` increments of at most ``max_step_m`` / ``max_step_rad``, paced so the
  commanded tool-tip speed stays below ``max_speed_m_s`` / ``max_angular_speed_rad_s``;
- while anything waits, ``measured_cp`` must stay fresh: older than ``state_timeout_s`` (or stamped 0,
  the dVRK's "invalid") means the arm or its link is gone; the driver then holds the arm (``move_cp`` to
  the last measured pose) and raises :class:`~bro_console.robot.driver.DriverFault`. Nothing is latched:
  the next command waits for the arm to come back (enabling and homing it again if it restarted);
- :meth:`DvrkDriver.stop` may be called from any thread: it latches, holds the arm, and makes the blocked
  motion raise at once.

The dVRK cannot cut autonomously in this set-up: it is an
:class:`~bro_console.robot.driver.OperatorCuts` driver. The loop asks the operator at its "cut" gate
(audited like every decision) and :meth:`DvrkDriver.operator_incision` reports the answer;
:meth:`DvrkDriver.execute_incision` refuses to cut.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from bro_console.camera.frames import RGBDFrame
from bro_console.robot.driver import DriverFault, IncisionReport, JointState, WorkspaceError
from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM, rotation_angle
from bro_console.robot.psm_model import JOINT_NAMES
from bro_console.robot.trajectory import JAW_OPEN_RAD, RetractionTrajectory
from bro_console.robot.transport import CrtkTransport, OperatingState, TimedPose


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box of allowed tool-tip goals, scene frame (metres)."""

    lower_m: tuple[float, float, float] = (-0.1, -0.1, 0.0)
    upper_m: tuple[float, float, float] = (0.1, 0.1, 0.15)

    def __post_init__(self) -> None:
        if not np.all(np.asarray(self.lower_m) < np.asarray(self.upper_m)):
            raise ValueError(f"lower_m must be below upper_m, got {self.lower_m} and {self.upper_m}")

    def contains(self, position: np.ndarray) -> bool:
        """True if the (3,) scene-frame position lies in the box (boundary included)."""
        return bool(np.all(position >= self.lower_m) and np.all(position <= self.upper_m))


@dataclass(frozen=True)
class DvrkDriverConfig:
    """Limits and timeouts of :class:`DvrkDriver` (units in the names)."""

    workspace: WorkspaceBox = field(default_factory=WorkspaceBox)
    max_speed_m_s: float = 0.02
    max_angular_speed_rad_s: float = 0.5
    max_step_m: float = 0.005
    max_step_rad: float = 0.1
    position_tolerance_m: float = 0.001
    state_timeout_s: float = 0.5
    move_timeout_s: float = 5.0
    ready_timeout_s: float = 15.0
    jaw_tolerance_rad: float = float(np.deg2rad(3.0))
    jaw_timeout_s: float = 5.0
    retreat_m: float = 0.01
    poll_s: float = 0.005


class DvrkDriver:
    """Driver of one dVRK PSM through a :class:`~bro_console.robot.transport.CrtkTransport`.

    Args:
        transport: CRTK client of the arm (e.g. :class:`bro_console.robot.ros1.Ros1Transport`).
        observe_frame: returns one RGB-D frame (the camera source); ``None`` if there is no camera.
        scene_from_arm: (4, 4) pose of the arm's CRTK base frame (the frame of measured_cp) in the
            scene frame; the default is the placement of the generated model (its RCM).
        config: limits and timeouts.
        joint_names: the arm's joint names in DH order (for :meth:`joint_state`).
    """

    def __init__(self, transport: CrtkTransport, *, observe_frame: Callable[[], RGBDFrame] | None = None,
                 scene_from_arm: np.ndarray = DEFAULT_SCENE_FROM_RCM,
                 config: DvrkDriverConfig = DvrkDriverConfig(),
                 joint_names: tuple[str, ...] = JOINT_NAMES) -> None:
        scene_from_arm = np.asarray(scene_from_arm, dtype=np.float64)
        if scene_from_arm.shape != (4, 4):
            raise ValueError(f"scene_from_arm must have shape (4, 4), got {scene_from_arm.shape}")
        self.transport = transport
        self.config = config
        self.joint_names = joint_names
        self._observe_frame = observe_frame
        self._scene_from_arm = scene_from_arm
        self._arm_from_scene = np.linalg.inv(scene_from_arm)
        self._stopped = threading.Event()
        # serialises motion sends with stop(): no increment can slip out after the stop's hold command
        self._send_lock = threading.Lock()

    @classmethod
    def over_ros1(cls, arm: str = "PSM1", **kwargs) -> "DvrkDriver":
        """A driver on a :class:`~bro_console.robot.ros1.Ros1Transport` for ``/<arm>/`` (ROS_MASTER_URI from
        the environment); ``kwargs`` go to the constructor."""
        from bro_console.robot.ros1 import Ros1Transport

        return cls(Ros1Transport(arm), **kwargs)

    # -- RobotDriver -------------------------------------------------------------------------------
    def observe(self) -> RGBDFrame:
        if self._observe_frame is None:
            raise DriverFault("no camera source is configured for this driver")
        return self._observe_frame()

    def execute_retraction(self, trajectory: RetractionTrajectory) -> None:
        if not isinstance(trajectory, RetractionTrajectory):
            raise ValueError(f"trajectory must be a RetractionTrajectory, got {type(trajectory).__name__}")
        for i, position in enumerate(trajectory.positions):
            self._check_workspace(position, f"waypoint {i}")
        self._ensure_ready()
        poses = trajectory.poses()
        for i, pose in enumerate(poses):
            self._move_to(pose)
            if i == 0 or trajectory.jaw_rad[i] != trajectory.jaw_rad[i - 1]:
                self._set_jaw(float(trajectory.jaw_rad[i]))

    def release(self) -> None:
        self._ensure_ready()
        self._set_jaw(JAW_OPEN_RAD)
        retreat = self.tool_pose()
        retreat[2, 3] += self.config.retreat_m
        if self.config.workspace.contains(retreat[:3, 3]):
            self._move_to(retreat)

    def execute_incision(self, points: np.ndarray) -> IncisionReport:
        raise DriverFault("the dVRK cannot cut autonomously: the operator cuts and confirms it at the loop's "
                          "cut gate (operator_incision)")

    def operator_incision(self, points: np.ndarray, performed: bool, seconds: float) -> IncisionReport:
        """The report of the cut the operator made (or did not make) by hand at ``points`` (OperatorCuts)."""
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or not np.all(np.isfinite(points)):
            raise ValueError(f"points must be a finite (n, 3) array with n >= 1, got shape {points.shape}")
        self._check_stopped()
        return IncisionReport(points, bool(performed), "operator", "cut made" if performed else "not cut",
                              float(seconds))

    def stop(self) -> None:
        self._stopped.set()
        with self._send_lock:
            self._hold()

    def clear_stop(self) -> None:
        self._stopped.clear()

    def joint_state(self) -> JointState:
        joints = self.transport.measured_js()
        if joints is None:
            raise DriverFault(f"no measured_js received from /{self.transport.arm}")
        if set(self.joint_names) <= set(joints.names):
            order = [joints.names.index(n) for n in self.joint_names]
            positions = joints.positions[order]
        else:
            positions = joints.positions[: len(self.joint_names)]
        jaw = self.transport.jaw_measured_js()
        jaw_rad = float(jaw.positions[0]) if jaw is not None and len(jaw.positions) else 0.0
        return JointState(self.joint_names, positions.copy(), jaw_rad, joints.received_s)

    # -- registration ------------------------------------------------------------------------------
    def make_ready(self) -> None:
        """Wait for the arm to publish, enable it and home it if needed (DriverFault on timeout)."""
        self._ensure_ready()

    def move_tool_to(self, pose: np.ndarray) -> None:
        """Move the tool tip to ``pose`` ((4, 4), scene frame) inside the workspace box at the speed limit
        (what a retraction waypoint gets: checked, enabled and homed if needed, speed-limited increments)."""
        pose = np.asarray(pose, dtype=np.float64)
        self._check_workspace(pose[:3, 3], "tool-tip goal")
        self._ensure_ready()
        self._move_to(pose)

    def measured_cp(self) -> np.ndarray:
        """Current measured tool-tip pose (4, 4) in the arm's base frame (as the arm reports it); DriverFault
        if stale."""
        return self._fresh_pose().pose.copy()

    # -- helpers -----------------------------------------------------------------------------------
    def tool_pose(self) -> np.ndarray:
        """Current measured tool-tip pose (4, 4) in the scene frame; DriverFault if stale."""
        return self._scene_from_arm @ self._fresh_pose().pose

    def _check_workspace(self, position: np.ndarray, what: str) -> None:
        if not self.config.workspace.contains(position):
            box = self.config.workspace
            raise WorkspaceError(f"{what} at {np.round(position, 4).tolist()} m is outside the workspace box "
                                 f"{list(box.lower_m)}..{list(box.upper_m)} m (scene frame); nothing was sent")

    def _check_stopped(self) -> None:
        if self._stopped.is_set():
            raise DriverFault("emergency stop is active; call clear_stop() to re-arm the driver")

    def _measured(self) -> tuple[TimedPose | None, float]:
        """Latest measured_cp and its age in seconds (inf if missing or flagged invalid)."""
        measured = self.transport.measured_cp()
        if measured is None or measured.stamp_s == 0.0:
            return None, float("inf")
        return measured, time.monotonic() - measured.received_s

    def _fresh_pose(self) -> TimedPose:
        measured, age = self._measured()
        if measured is None or age > self.config.state_timeout_s:
            self._hold()
            raise DriverFault(f"measured_cp from /{self.transport.arm} is stale or missing "
                              f"(age {age:.3f} s > {self.config.state_timeout_s} s); arm stopped")
        return measured

    def _hold(self) -> None:
        # best effort: with a dead link this send goes nowhere, with a live one it halts the arm in place
        measured = self.transport.measured_cp()
        if measured is not None and measured.stamp_s != 0.0:
            self.transport.move_cp(measured.pose)

    def _wait(self, done: Callable[[], bool], timeout_s: float, what: str, *, require_fresh: bool = True,
              resend: Callable[[], None] | None = None, resend_every_s: float = 0.5) -> None:
        """Poll ``done`` until true; fault on stop, stale state or timeout. ``resend`` repeats an idempotent
        command now and then, since a command sent while the arm was reconnecting may have been lost."""
        start = time.monotonic()
        deadline, next_resend = start + timeout_s, start + resend_every_s
        while True:
            self._check_stopped()
            if require_fresh:
                self._fresh_pose()
            if done():
                return
            now = time.monotonic()
            if now > deadline:
                self._hold()
                raise DriverFault(f"{what} not reached within {timeout_s} s on /{self.transport.arm}")
            if resend is not None and now >= next_resend:
                resend()
                next_resend = now + resend_every_s
            self._stopped.wait(self.config.poll_s)

    def _ensure_ready(self) -> None:
        """Wait for the arm to publish, then enable and home it if needed (DriverFault on timeout)."""
        self._check_stopped()
        timeout = self.config.ready_timeout_s

        def state_is(predicate: Callable[[OperatingState], bool]) -> bool:
            state = self.transport.operating_state()
            return state is not None and predicate(state)

        self._wait(lambda: self._measured()[1] <= self.config.state_timeout_s and self.transport.commands_connected()
                   and state_is(lambda _: True), timeout,
                   "fresh measured_cp and operating_state (is the arm running?)", require_fresh=False)
        if not state_is(lambda s: s.state == "ENABLED"):
            def enable() -> None:
                self._send(lambda: self.transport.state_command("enable"))

            enable()
            self._wait(lambda: state_is(lambda s: s.state == "ENABLED"), timeout, "state ENABLED", resend=enable)
        if not state_is(lambda s: s.is_homed):
            def home() -> None:
                self._send(lambda: self.transport.state_command("home"))

            home()
            self._wait(lambda: state_is(lambda s: s.is_homed and not s.is_busy), timeout, "homing",
                       resend=lambda: None if state_is(lambda s: s.is_busy) else home(), resend_every_s=1.0)

    def _send(self, command: Callable[[], None]) -> None:
        """Send one command to the arm unless the emergency stop is active (atomic with :meth:`stop`)."""
        with self._send_lock:
            self._check_stopped()
            command()

    def _send_move_cp(self, pose_scene: np.ndarray) -> None:
        self._check_workspace(pose_scene[:3, 3], "move_cp goal")
        self._send(lambda: self.transport.move_cp(self._arm_from_scene @ pose_scene))

    def _move_to(self, target: np.ndarray) -> None:
        """Move the tool tip to ``target`` ((4, 4), scene frame) in speed-limited increments and converge."""
        start = self.tool_pose()
        # both ends inside the (convex) box keep every increment inside it
        self._check_workspace(start[:3, 3], "the arm's current position")
        distance = float(np.linalg.norm(target[:3, 3] - start[:3, 3]))
        angle = rotation_angle(target[:3, :3] @ start[:3, :3].T)
        n_steps = max(1, int(np.ceil(max(distance / self.config.max_step_m, angle / self.config.max_step_rad))))
        step_s = max(distance / self.config.max_speed_m_s, angle / self.config.max_angular_speed_rad_s) / n_steps
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([start[:3, :3], target[:3, :3]])))
        for k in range(1, n_steps + 1):
            s = k / n_steps
            goal = np.eye(4)
            goal[:3, :3] = slerp([s]).as_matrix()[0]
            goal[:3, 3] = (1.0 - s) * start[:3, 3] + s * target[:3, 3]
            self._send_move_cp(goal)
            sent = time.monotonic()
            self._wait(lambda: time.monotonic() - sent >= step_s, step_s + 1.0, "pacing")

        def converged() -> bool:
            state = self.transport.operating_state()
            error = np.linalg.norm(self.tool_pose()[:3, 3] - target[:3, 3])
            return bool(error <= self.config.position_tolerance_m) and state is not None and not state.is_busy

        self._wait(converged, self.config.move_timeout_s, f"goal {np.round(target[:3, 3], 4).tolist()} m",
                   resend=lambda: self._send_move_cp(target), resend_every_s=1.0)

    def _set_jaw(self, angle_rad: float) -> None:
        """Command the jaw and wait until it is there or has stalled (closed on tissue)."""
        self._send(lambda: self.transport.jaw_move_jp(angle_rad))
        history: list[tuple[float, float]] = []
        start = time.monotonic()

        def settled() -> bool:
            jaw = self.transport.jaw_measured_js()
            if jaw is None or jaw.received_s < start:
                return False
            now, value = time.monotonic(), float(jaw.positions[0])
            history.append((now, value))
            if abs(value - angle_rad) <= self.config.jaw_tolerance_rad:
                return True
            recent = [v for t, v in history if now - t <= 0.3]
            return now - start > 0.3 and max(recent) - min(recent) < np.deg2rad(0.5)

        self._wait(settled, self.config.jaw_timeout_s, f"jaw angle {np.rad2deg(angle_rad):.1f} deg")
