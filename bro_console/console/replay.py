"""Step through a stored session in the console (``bro-console serve --replay FILE``): nothing is re-run.

The tissue is the session's simulated scene at rest (rebuilt from its scene name and seed); each step's
map, cloud, proposals and decisions come from the store.
"""

from __future__ import annotations

from bro_console.console.app import Console
from bro_console.console.from_record import view_from_record
from bro_console.console.view_state import ConsoleView
from bro_console.loop import commands as oc
from bro_console.loop.array_types import Floats
from bro_console.loop.scene_surface import SimulatedSurface
from bro_console.records import StepRecord
from bro_console.store import Replay


def stored_step_view(record: StepRecord, query_points: Floats, scene: SimulatedSurface, acquisition: str,
                     n_steps: int) -> ConsoleView:
    """The console view of a stored simulated step: its map, cloud, proposals, decisions and cut discs.

    Args:
        record: the stored step.  query_points: (N, 3) the session's grid.
        scene: the session's simulated scene (tissue at rest, camera, disc geometry).
        acquisition: the session's acquisition function.  n_steps: steps in the session.
    """
    vertices, faces = scene.rest_surface()
    removed = record.driver_state.get("removed_discs", [])
    centres, radii = scene.disc_geometry(removed)
    decisions = ", ".join(f"{d.gate} {d.kind} by {d.operator}" for d in record.decisions)
    return view_from_record(
        record, query_points=query_points, tissue_vertices=vertices, tissue_faces=faces,
        acquisition=acquisition, ground_truth=record.truth, latest_step=n_steps - 1,
        cut_disc_centres=centres, cut_disc_radii=radii,
        camera=scene.camera_pose,
        status=f"replay: step {record.index} of {n_steps - 1} ({decisions or 'no decisions'})")


class ReplayController:
    """Answer the console's step-through commands from a :class:`~bro_console.store.Replay`.

    Args:
        replay: the stored session, positioned at its first step.
        console: the console to draw into.
        query_points: (N, 3) the session's grid.
        scene: the session's simulated scene (for the tissue mesh, the camera and the disc geometry).
        acquisition: the session's acquisition function name.
    """

    def __init__(self, replay: Replay, console: Console, query_points: Floats, scene: SimulatedSurface,
                 acquisition: str) -> None:
        self.replay, self.console, self.query_points, self.scene = replay, console, query_points, scene
        self.acquisition = acquisition

    def view(self, index: int) -> ConsoleView:
        """The console view of stored step ``index``."""
        return stored_step_view(self.replay.seek(index), self.query_points, self.scene, self.acquisition,
                                len(self.replay))

    def on_command(self, command: oc.OperatorCommand) -> None:
        """Show the requested step; refuse anything that would act (a replay changes nothing)."""
        if isinstance(command, oc.ShowStep):
            if not 0 <= command.target_step < len(self.replay):
                self.console.refuse(command, f"the session has steps 0..{len(self.replay) - 1}")
                return
            self.console.show(self.view(command.target_step))
        elif isinstance(command, oc.PickQueryPoint):
            return
        else:
            self.console.refuse(command, "this is a replay of a stored session: nothing can be approved or changed")
