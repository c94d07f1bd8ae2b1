"""The protocol every robot backend implements (simulator, dVRK), and the records it returns.

The dissection loop talks to a :class:`RobotDriver` only: it observes, carries out a planned retraction
(grasp, carry along the waypoints, hold), releases, has an incision carried out, and can stop the arm at
once from any thread. Any failure of the arm or its link is a :class:`DriverFault`; the loop pauses on it,
keeps its state, and retries the command once the operator says the arm is back.

A driver backed by a simulator also implements :class:`SimulatedBackend` (checked with ``isinstance``):
it knows the ground truth (:class:`GroundTruth`), the tissue's centre, can replay its last retraction
(:class:`RetractionMotion`) and can report and restore its state for a resumed session. A driver whose
arm cannot cut (the dVRK here) implements :class:`OperatorCuts`: the loop then asks the operator at its
"cut" gate instead of calling ``execute_incision``. Nothing else in the package asks a driver what it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Protocol, runtime_checkable

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.robot.trajectory import RetractionTrajectory

if TYPE_CHECKING:  # the simulator (numba, open3d) is imported only by simulated backends
    from bro_console.sim.dissection import SimulatedDissection


class DriverFault(RuntimeError):
    """The arm cannot carry out or finish a command (lost link, stale state, not converged, stopped).

    The driver has stopped the arm where possible. It keeps no latched fault state: once the cause is gone
    (the arm publishes again) the next command works; an emergency stop stays latched until
    :meth:`RobotDriver.clear_stop`.
    """


class WorkspaceError(DriverFault, ValueError):
    """A commanded goal lies outside the driver's workspace box; nothing was sent to the arm."""


@dataclass(frozen=True)
class JointState:
    """Joint state of the arm, for rendering.

    Attributes:
        names: joint names in DH order.
        positions: (6,) float64, rad (m for the insertion joint).
        jaw_rad: jaw opening angle, rad.
        timestamp_s: time of the measurement in seconds (monotonic clock of the driver's process).
    """

    names: tuple[str, ...]
    positions: np.ndarray
    jaw_rad: float
    timestamp_s: float


@dataclass(frozen=True)
class IncisionReport:
    """Outcome of :meth:`RobotDriver.execute_incision`.

    Attributes:
        points: (n, 3) float64, metres, scene frame: the incision points that were requested.
        performed: True if the cut was made (simulator) or the operator confirmed it was made (real robot).
        performed_by: "simulator", "operator" or "robot".
        note: free text from the backend or the operator (why it was not performed, etc.).
        seconds: wall time from the request to the outcome.
    """

    points: np.ndarray
    performed: bool
    performed_by: str
    note: str
    seconds: float


@runtime_checkable
class RobotDriver(Protocol):
    """Backend-independent arm interface used by the dissection loop.

    Every motion method blocks until the motion has finished (or raises :class:`DriverFault`); ``stop``
    may be called from any other thread and makes a blocked motion raise :class:`DriverFault` at once.
    """

    def observe(self) -> RGBDFrame:
        """One RGB-D frame of the scene (camera frame + ``camera_to_scene``)."""
        ...

    def execute_retraction(self, trajectory: RetractionTrajectory) -> None:
        """Grasp at the trajectory's grasp point, carry along its waypoints, and hold at the last one."""
        ...

    def release(self) -> None:
        """Open the jaw, letting the held tissue go, and back off from it."""
        ...

    def execute_incision(self, points: np.ndarray) -> IncisionReport:
        """Cut at ``points`` ((n, 3) float64, metres, scene frame), or have the operator do it."""
        ...

    def stop(self) -> None:
        """Emergency stop: halt the arm now (callable from any thread); latched until :meth:`clear_stop`."""
        ...

    def clear_stop(self) -> None:
        """Re-arm the driver after :meth:`stop`."""
        ...

    def joint_state(self) -> JointState:
        """The arm's current joint state (for rendering)."""
        ...


@runtime_checkable
class OperatorCuts(Protocol):
    """A driver whose arm does not cut: the operator cuts by hand and says whether it was done.

    The loop opens its "cut" gate for that answer (a proposal like every other: named by its id, refused
    when stale, stored with who answered and when) and never calls ``execute_incision``; the driver turns
    the answer into its :class:`IncisionReport`.
    """

    def operator_incision(self, points: np.ndarray, performed: bool, seconds: float) -> IncisionReport:
        """The report of the operator's cut at ``points`` ((n, 3) metres, scene frame): made or not, and how
        long the answer took. Raises DriverFault when the arm is emergency-stopped."""
        ...


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Simulation truth at one moment.

    Attributes:
        attached: (N,) int64 y_t in {0, 1}.
        discs_left: attachment discs still attached.
        visible: (N,) bool, query points the camera sees now (ray cast, the arm occluding).
    """

    attached: np.ndarray
    discs_left: int
    visible: np.ndarray


@dataclass(frozen=True, eq=False)
class RetractionMotion:
    """The last retraction as frames a viewer can replay.

    Attributes:
        tissue_frames: the tissue's node positions, (V, 3) each, metres, scene frame, one per load step.
        arm_joints: the arm's joints (6,) at each frame, None where its carry waypoint is off the arm's
            wrist-straight model (the viewer keeps the arm where it was).
        jaw_rad: the jaw angle while holding, rad.
    """

    tissue_frames: tuple[np.ndarray, ...]
    arm_joints: tuple[np.ndarray | None, ...]
    jaw_rad: float


@dataclass(frozen=True)
class MotionFrame:
    """One settled load step of a retraction while the solve is still running (streamed to a viewer).

    Attributes:
        index, count: load step ``index`` of ``count`` (1-based; a retried solve starts again at 1).
        tissue: the tissue's node positions, (V, 3) metres, scene frame.
        arm_joints: the arm's joints (6,) following the carry waypoint of this load step, or None where
            it is off the wrist-straight model.
        jaw_rad: the jaw angle while holding, rad.
    """

    index: int
    count: int
    tissue: np.ndarray
    arm_joints: np.ndarray | None
    jaw_rad: float


MotionListener = Callable[[MotionFrame], None]
"""Receives each :class:`MotionFrame` on the thread that runs the retraction; must return quickly."""


@runtime_checkable
class SimulatedBackend(Protocol):
    """What a simulator-backed driver adds to :class:`RobotDriver` (see the module docstring)."""

    @property
    def world(self) -> SimulatedDissection:
        """The simulated scene: tissue surface, camera, discs."""
        ...

    def ground_truth(self) -> GroundTruth:
        """The attachment truth y_t, the discs left and the camera's ray-cast visibility, now."""
        ...

    def tissue_centre(self) -> np.ndarray:
        """(2,) the centre of the query points under the tissue, metres (the paper's plane centre)."""
        ...

    def last_motion(self) -> RetractionMotion | None:
        """The retraction being held, as replayable frames, or None when nothing is held."""
        ...

    def stream_motion(self, listener: MotionListener | None) -> None:
        """Send every load step of the following retractions to ``listener`` as it settles (None: stop)."""
        ...

    def state_json(self) -> dict[str, Any]:
        """JSON state stored with each step (what :meth:`restore` needs)."""
        ...

    def restore(self, state: dict[str, Any]) -> None:
        """Bring a freshly built backend to a stored state (the same discs cut, tissue at rest)."""
        ...
