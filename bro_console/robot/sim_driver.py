"""The simulator behind the robot-driver interface the loop uses (the dVRK driver has the same methods).

The simulated PSM's job is the retraction the simulator's mechanics carry out (grasp the lifted side's
far edge, carry it along the goal-shape arc, hold); an incision removes the discs the cut points hit.
An emergency stop aborts at the next load step boundary and lays the tissue back at rest.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.core.retraction import RetractionPlane
from bro_console.loop.engine import GroundTruth
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.incision import IncisionResult
from bro_console.sim.mechanics import RetractionResult, top_surface_nodes


class EmergencyStopped(RuntimeError):
    """The driver was stopped; it refuses motion until :meth:`SimDriver.clear_stop`."""


class SimDriver:
    """Drive a :class:`SimulatedDissection` like a robot.

    Args:
        sim: the simulated scene.
    """

    backend = "sim"

    def __init__(self, sim: SimulatedDissection) -> None:
        self.sim = sim
        self.last_retraction: RetractionResult | None = None
        self.removed_discs: list[int] = []
        self._stopped = threading.Event()
        self._top_nodes = top_surface_nodes(sim.scene.mesh)

    def _check_running(self) -> None:
        if self._stopped.is_set():
            raise EmergencyStopped("the simulated arm is emergency-stopped")

    def execute_retraction(self, plane: RetractionPlane, q_star_index: int) -> RetractionResult | None:
        """Grasp and retract about ``plane`` (q* is what the plane is meant to expose); hold the tissue.

        A plane whose lifted side holds no tissue (q* lies in the grid's margin, already in view) needs
        no motion: nothing is grasped and None is returned.
        """
        self._check_running()
        if not np.any(plane.lifted(self.sim.positions[self._top_nodes])):
            self.last_retraction = None
            return None
        result = self.sim.retract(plane)
        if self._stopped.is_set():  # stopped while the solver ran: do not hold a half-finished pose
            self.sim.release()
            raise EmergencyStopped("emergency stop during the retraction; tissue released")
        self.last_retraction = result
        return result

    def observe(self) -> RGBDFrame:
        """The fixed camera's RGB-D frame of the current tissue state."""
        return self.sim.observe()

    def release(self) -> None:
        """Open the jaw: the tissue lies back at rest."""
        self.sim.release()
        self.last_retraction = None

    def execute_incision(self, points: np.ndarray) -> IncisionResult:
        """Cut at ``points`` (k, 3) metres; the discs hit are removed."""
        self._check_running()
        result = self.sim.incise(points)
        self.removed_discs.extend(result.removed)
        return result

    def stop(self) -> None:
        """Emergency stop (thread-safe): refuse all further motion."""
        self._stopped.set()

    def clear_stop(self) -> None:
        """Accept motion again after an emergency stop."""
        self._stopped.clear()

    def ground_truth(self) -> GroundTruth:
        """The simulator's attachment truth y_t and the number of discs left."""
        return GroundTruth(self.sim.truth(), self.sim.discs_left)

    def state_json(self) -> dict[str, Any]:
        """Driver state stored with each step (what :meth:`restore` needs to rebuild it)."""
        state: dict[str, Any] = {
            "backend": self.backend,
            "removed_discs": sorted(int(i) for i in self.removed_discs),
            "discs_left": self.sim.discs_left,
            "stopped": self._stopped.is_set(),
        }
        if self.last_retraction is not None:
            r = self.last_retraction
            state["last_retraction"] = {
                "seconds": r.seconds, "residual_n": r.residual_n, "inverted_elements": r.inverted_elements,
                "max_pin_drift_m": r.max_pin_drift_m, "grasp_error_m": r.grasp_error_m,
            }
        return state

    def restore(self, state: dict[str, Any]) -> None:
        """Bring a freshly sampled scene to a stored state: the same discs cut, tissue at rest."""
        removed = [int(i) for i in state.get("removed_discs", [])]
        self.sim.release()
        self.sim.mechanics.detach(removed)
        self.removed_discs = removed
