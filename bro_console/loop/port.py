"""The one interface a front end (the viser console, or any later one) has to a running dissection loop.

A front end never touches the driver, the simulator or the loop's internals. It reads a typed snapshot
(:class:`~bro_console.loop.shared_state.LoopSnapshot`) and the committed records, hears typed events
(:data:`~bro_console.loop.events.LoopEvent`, motion frames of a simulated retraction included), and sends
typed commands, one vocabulary from the browser to the loop thread (:mod:`bro_console.loop.commands`),
through one entry point, :meth:`LoopPort.send`: the port says what each means now
(:func:`~bro_console.loop.command_meaning.to_loop`), queues it for the loop thread (a gate decision with the
proposal and what the sending tab showed) and answers :data:`~bro_console.loop.command_meaning.Outcome`
(accepted, or the refusal's reason); the emergency stop alone acts at once. What it draws around the map
(the tissue surface, the camera, the cut discs, the arm) comes through :class:`SceneSurface` and the arm
methods of :class:`LoopPort`, already in scene-frame arrays.

:class:`bro_console.loop.runner.LoopRunner` implements the port for a :class:`DissectionLoop`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from bro_console.core.exposure import ExposurePolicy
from bro_console.loop.array_types import Floats, Indices
from bro_console.camera.frames import CameraIntrinsics, CameraPose, RGBDFrame
from bro_console.loop.arm_drawing import ArmLinkMesh
from bro_console.loop.command_meaning import Outcome
from bro_console.loop.commands import OperatorCommand
from bro_console.loop.events import LoopEvent
from bro_console.loop.gates import OnScreen, RetractionProposal
from bro_console.loop.shared_state import LoopSnapshot
from bro_console.records import StepRecord
from bro_console.registration.calibration import Registration
from bro_console.registration.session_check import StartCheck
from bro_console.robot.status import ArmReadout

__all__ = ["ArmLinkMesh", "ArmReadout", "LoopPort", "PortSession", "SceneSurface"]
"""The port's vocabulary (ArmLinkMesh and ArmReadout come from the loop side's arm code: a front end
imports them from here, never from robot/)."""


@dataclass(frozen=True, eq=False)
class PortSession:
    """What stays fixed while the loop runs.

    Attributes:
        query_points: (N, 3) float64, metres, scene frame, z = 0: the grid Q.
        session_id: the session in the store, or None (no store).
        max_steps: the run's step limit.
        prior_mean, prior_std: (N,) the prior map's exact moments (what step 0 is decided on).
        first_retraction: the proposal of the loop's first step when it starts at step 0, else None.
        simulated: the world is a simulator's (its discs and their truth are known).
        tissue_centre: (2,) metres, the point the centre half-planes pass through.
        exposure: the loop's exposure policy (what it does when a retraction did not expose q*).
    """

    query_points: Floats
    session_id: int | None
    max_steps: int
    prior_mean: Floats
    prior_std: Floats
    first_retraction: RetractionProposal | None
    simulated: bool
    tissue_centre: Floats
    exposure: ExposurePolicy


class SceneSurface(Protocol):
    """The world around the map, as a front end draws it (scene frame, metres)."""

    @property
    def camera_pose(self) -> CameraPose:
        """The depth camera's intrinsics and pose."""
        ...

    def surface(self) -> tuple[Floats, Indices]:
        """The tissue now: (V, 3) vertices and (F, 3) faces."""
        ...

    def rest_surface(self) -> tuple[Floats, Indices]:
        """The tissue at rest (a stored step is drawn on it): vertices and faces."""
        ...

    def cut_discs(self) -> tuple[Floats, Floats] | None:
        """Centres (D, 3) and radii (D,) of the attachment discs cut so far, or None when unknown."""
        ...


class LoopPort(Protocol):
    """A running loop as a front end sees it (module docstring)."""

    @property
    def session(self) -> PortSession:
        """What stays fixed while the loop runs."""
        ...

    @property
    def scene(self) -> SceneSurface:
        """The world around the map."""
        ...

    def snapshot(self) -> LoopSnapshot:
        """The loop now (immutable)."""
        ...

    def last_record(self) -> StepRecord | None:
        """The last committed step, or None."""
        ...

    def stored_step(self, index: int) -> StepRecord | None:
        """Committed step ``index`` (from the store, or the last record), or None."""
        ...

    def subscribe(self, callback: Callable[[LoopEvent], None]) -> Callable[[], None]:
        """Hear every later event on a thread of its own; returns an unsubscribe function."""
        ...

    def send(self, command: OperatorCommand, on_screen: OnScreen | None = None) -> Outcome:
        """Hand ``command`` to the loop (from any thread): what it means now, with ``on_screen`` what the
        sending tab showed (a decision is bound to it), queued for the loop thread. A decision or Reset stop
        waits for the loop thread's answer; Pause, Resume and the settings are queued (applied at the next
        stage boundary); an :class:`~bro_console.loop.commands.EmergencyStop` stops at once. Returns
        :class:`~bro_console.loop.command_meaning.Accepted` or the
        :class:`~bro_console.loop.command_meaning.Refusal` with its reason."""
        ...

    def emergency_stop(self) -> None:
        """Halt the arm now (never queued)."""
        ...

    def arm_links(self) -> tuple[ArmLinkMesh, ...]:
        """The arm's link meshes at its measured joints (empty when the arm does not answer)."""
        ...

    def arm_readout(self, fault: str | None) -> ArmReadout:
        """The arm panel's reading (joints against limits, tool pose, operating state)."""
        ...

    def tool_tip_pixel(self, intrinsics: CameraIntrinsics) -> tuple[float, float] | None:
        """Where the registration puts the tool tip in the camera image, or None."""
        ...

    def first_frame(self) -> RGBDFrame | None:
        """A camera frame to show before the first step (a simulator renders one freely), or None."""
        ...

    def grasp_preview(self, tissue_vertices: Floats, plane: tuple[float, float, float]) -> Floats | None:
        """Where the arm will grasp for ``plane`` on the surface ``tissue_vertices`` (V, 3), or None."""
        ...

    def follows_arm(self) -> bool:
        """Whether the arm moves between events while the loop retracts (a real or emulated one: redraw it
        from :meth:`arm_links`); a simulated retraction comes as motion-frame events instead."""
        ...

    @property
    def start_check(self) -> StartCheck | None:
        """The session-start check of the registration, once :meth:`start` ran it (None: not run)."""
        ...

    @property
    def registration(self) -> Registration | None:
        """The camera-arm registration in use, or None."""
        ...

    def start(self) -> None:
        """Start the loop thread."""
        ...

    def join(self, timeout_s: float | None = None) -> None:
        """Wait for the loop thread to end."""
        ...

    def close(self, timeout_s: float = 30.0) -> None:
        """Emergency-stop an unfinished loop and end its thread."""
        ...
