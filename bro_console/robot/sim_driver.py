"""The simulator behind the :class:`~bro_console.robot.driver.RobotDriver` protocol (as the dVRK driver).

A retraction trajectory is carried out by the simulator's mechanics: the jaw closes on the lifted side's
far edge and the grasp follows the goal-shape arc of the trajectory's plane (see
:mod:`bro_console.sim.mechanics`); the simulated PSM follows the trajectory's waypoints (wrist-straight
joints of :class:`~bro_console.robot.dh_kinematics.DhKinematics`) and, while it holds the tissue, is an
occluder for the camera, as the real arm is. On release the arm backs off out of the camera's view.
An incision removes the attachment discs the cut points hit.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.robot.arm_mesh import ArmMesh
from bro_console.robot.dh_kinematics import DhKinematics
from bro_console.robot.driver import (DriverFault, GroundTruth, IncisionReport, JointState, MotionFrame,
                                     MotionListener, RetractionMotion)
from bro_console.robot.psm_model import JOINT_NAMES
from bro_console.robot.trajectory import JAW_OPEN_RAD, RetractionTrajectory
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.errors import RetractionAborted
from bro_console.sim.mechanics import RetractionResult, top_surface_nodes


@dataclass(frozen=True)
class SimIncisionReport(IncisionReport):
    """An :class:`IncisionReport` with the simulator's ground truth of the cut.

    Attributes:
        removed_discs: indices of the discs the cut removed.
        accuracy: fraction of the cut points inside an attached disc (radius + 5 mm); NaN for no points.
        accuracy_any_disc: the same against every original disc, cut or not; NaN for no points.
    """

    removed_discs: tuple[int, ...] = ()
    accuracy: float = float("nan")
    accuracy_any_disc: float = float("nan")


class SimDriver:
    """Drive a :class:`SimulatedDissection` like the robot (a :class:`RobotDriver` and a
    :class:`~bro_console.robot.driver.SimulatedBackend`).

    Args:
        sim: the simulated scene.
        arm: the arm model used for joint states and occlusion (default: the generated PSM URDF).
        kinematics: the arm's kinematics (default: the DH model at the default RCM placement).
    """

    backend = "sim"

    def __init__(self, sim: SimulatedDissection, arm: ArmMesh | None = None,
                 kinematics: DhKinematics | None = None) -> None:
        self._sim = sim
        self.arm = ArmMesh() if arm is None else arm
        self.kinematics = DhKinematics() if kinematics is None else kinematics
        self._held: tuple[RetractionResult, RetractionTrajectory] | None = None
        self.removed_discs: list[int] = []
        self._joints = np.zeros(len(JOINT_NAMES))
        self._jaw = JAW_OPEN_RAD
        self._stopped = threading.Event()
        self._top_nodes = top_surface_nodes(sim.scene.mesh)
        self._listener: MotionListener | None = None

    @property
    def world(self) -> SimulatedDissection:
        """The simulated scene this driver moves."""
        return self._sim

    def tissue_centre(self) -> np.ndarray:
        """(2,) the centre of the query points under the tissue's rest footprint, metres."""
        return self._sim.tissue_centre()

    def last_motion(self) -> RetractionMotion | None:
        """The held retraction's load-step frames with the arm following the carry waypoints."""
        if self._held is None:
            return None
        result, trajectory = self._held
        n = len(result.frames)
        joints = tuple(self._carry_joints(trajectory, k, n) for k in range(1, n + 1))
        return RetractionMotion(tuple(result.frames), joints, float(trajectory.jaw_rad[-1]))

    def stream_motion(self, listener: MotionListener | None) -> None:
        """Send every load step of the following retractions to ``listener`` as it settles (None: stop)."""
        self._listener = listener

    def _carry_joints(self, trajectory: RetractionTrajectory, k: int, n: int) -> np.ndarray | None:
        """The arm's joints at load step k of n: the carry waypoint at the same fraction of the arc."""
        carry = trajectory.carry_positions
        try:
            return self.kinematics.wrist_straight_joints(carry[round(k / n * (len(carry) - 1))])
        except ValueError:  # off the wrist-straight model: the viewer keeps the arm where it was
            return None

    def _check_running(self) -> None:
        if self._stopped.is_set():
            raise DriverFault("the simulated arm is emergency-stopped")

    def execute_retraction(self, trajectory: RetractionTrajectory) -> None:
        """Grasp, carry along the trajectory's goal-shape arc and hold (blocking; see the module docstring)."""
        if not isinstance(trajectory, RetractionTrajectory):
            raise ValueError(f"trajectory must be a RetractionTrajectory, got {type(trajectory).__name__}")
        self._check_running()
        plane = trajectory.plane
        if not np.any(plane.lifted(self._sim.positions[self._top_nodes])):
            raise ValueError(f"the plane {plane.as_tuple()} lifts no tissue")
        listener = self._listener
        jaw = float(trajectory.jaw_rad[-1])

        def settled(k: int, n: int, positions: np.ndarray) -> None:
            if listener is not None:
                listener(MotionFrame(k, n, positions, self._carry_joints(trajectory, k, n), jaw))

        try:
            result = self._sim.retract(plane, trajectory.angle_rad, should_abort=self._stopped.is_set,
                                       on_frame=settled)
        except RetractionAborted as stop:
            raise DriverFault(f"emergency stop during the retraction: {stop}") from None
        self._held = (result, trajectory)
        self._joints = self.kinematics.wrist_straight_joints(trajectory.positions[-1])
        self._jaw = float(trajectory.jaw_rad[-1])
        self._sim.occluders = (self.arm.triangles(self._joints, self._jaw),)

    def observe(self) -> RGBDFrame:
        """The fixed camera's RGB-D frame of the current state (the holding arm occludes)."""
        return self._sim.observe(timestamp_s=time.monotonic())

    def release(self) -> None:
        """Open the jaw and back off: the tissue lies back at rest, the arm leaves the camera's view."""
        self._sim.release()
        self._sim.occluders = ()
        self._held = None
        self._joints = np.zeros(len(JOINT_NAMES))  # back at the home pose, tool retracted to the RCM side
        self._jaw = JAW_OPEN_RAD

    def execute_incision(self, points: np.ndarray) -> SimIncisionReport:
        """Cut at ``points`` ((k, 3) metres, scene frame); the discs hit are removed."""
        self._check_running()
        start = time.perf_counter()
        result = self._sim.incise(points)
        self.removed_discs.extend(result.removed)
        return SimIncisionReport(
            points=np.asarray(points, dtype=np.float64), performed=True, performed_by="simulator",
            note=f"removed discs {list(result.removed)}", seconds=time.perf_counter() - start,
            removed_discs=result.removed, accuracy=float(result.accuracy),
            accuracy_any_disc=float(result.accuracy_any_disc),
        )

    def stop(self) -> None:
        """Emergency stop (thread-safe): refuse all further motion until :meth:`clear_stop`."""
        self._stopped.set()

    def clear_stop(self) -> None:
        """Accept motion again after an emergency stop."""
        self._stopped.clear()

    @property
    def stopped(self) -> bool:
        """Emergency-stopped: no motion until :meth:`clear_stop`."""
        return self._stopped.is_set()

    @property
    def holding(self) -> bool:
        """The arm holds a retracted tissue (between a retraction and the release)."""
        return self._held is not None

    def joint_state(self) -> JointState:
        """The simulated arm's joints (for rendering)."""
        return JointState(JOINT_NAMES, self._joints.copy(), self._jaw, time.monotonic())

    def ground_truth(self) -> GroundTruth:
        """The simulator's attachment truth y_t, the number of discs left and the ray-cast visibility."""
        return GroundTruth(self._sim.truth(), self._sim.discs_left, self._sim.visible())

    def state_json(self) -> dict[str, Any]:
        """Driver state stored with each step (what :meth:`restore` needs to rebuild it)."""
        state: dict[str, Any] = {
            "backend": self.backend,
            "removed_discs": sorted(int(i) for i in self.removed_discs),
            "discs_left": self._sim.discs_left,
            "stopped": self._stopped.is_set(),
            "joints": [float(v) for v in self._joints],
        }
        if self._held is not None:
            r = self._held[0]
            state["last_retraction"] = {
                "seconds": r.seconds, "residual_n": r.residual_n, "inverted_elements": r.inverted_elements,
                "max_pin_drift_m": r.max_pin_drift_m, "grasp_error_m": r.grasp_error_m,
            }
        return state

    def restore(self, state: dict[str, Any]) -> None:
        """Bring a freshly sampled scene to a stored state: the same discs cut, tissue at rest."""
        removed = [int(i) for i in state.get("removed_discs", [])]
        self.release()
        self._sim.mechanics.detach(removed)
        self.removed_discs = removed
