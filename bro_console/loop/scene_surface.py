"""The world around the map as a front end draws it (:class:`~bro_console.loop.port.SceneSurface`): the
simulator's tissue and discs, or the surface a real camera saw (a height field over the query grid)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import numpy as np

from bro_console.camera.frames import CameraPose
from bro_console.camera.observed_world import ObservedWorld
from bro_console.loop.array_types import Floats, Indices
from bro_console.records import StepRecord
from bro_console.sim.dissection import SimulatedDissection


class SimulatedSurface:
    """A simulated dissection's tissue (moving with the retraction), camera and cut discs."""

    def __init__(self, sim: SimulatedDissection) -> None:
        self._sim = sim
        camera = sim.camera
        self._camera = CameraPose(camera.intrinsics, camera.camera_to_scene)

    @property
    def camera_pose(self) -> CameraPose:
        return self._camera

    def surface(self) -> tuple[Floats, Indices]:
        vertices, faces = self._sim.surface()
        return np.asarray(vertices), np.asarray(faces)

    def rest_surface(self) -> tuple[Floats, Indices]:
        _, faces = self._sim.surface()
        return np.asarray(self._sim.mechanics.rest), np.asarray(faces)

    def cut_discs(self) -> tuple[Floats, Floats] | None:
        return self.disc_geometry(self._sim.cut_discs())

    def disc_geometry(self, indices: Sequence[int]) -> tuple[Floats, Floats]:
        """Centres (D, 3) and radii (D,) of the scene's attachment discs ``indices`` (a stored step names its
        cut discs in its driver state, ``removed_discs``)."""
        return self._sim.disc_geometry(indices) if len(indices) else (np.zeros((0, 3)), np.zeros(0))


def stored_session_surface(scene: str, seed: int) -> SimulatedSurface:
    """The simulated scene of a stored session (its scene name and seed), at rest: what a replay draws on."""
    from bro_console.sim.config import load_scene_config

    return SimulatedSurface(SimulatedDissection.sample(load_scene_config(scene), seed))


class ObservedSurface:
    """The surface as the camera saw it at the last committed step (no discs are known on a real robot).

    Args:
        world: the observed world laid over the first frame.
        last_record: the loop's last committed record (its cloud reshapes the height field).
    """

    def __init__(self, world: ObservedWorld, last_record: Callable[[], StepRecord | None]) -> None:
        self._world = world
        self._last_record = last_record
        self._lock = threading.Lock()
        self._shown: int | None = None

    @property
    def camera_pose(self) -> CameraPose:
        return self._world.camera

    def surface(self) -> tuple[Floats, Indices]:
        record = self._last_record()
        with self._lock:
            if record is not None and record.index != self._shown:
                self._world.update(record.cloud)
                self._shown = record.index
            vertices, faces = self._world.surface()
        return np.asarray(vertices), np.asarray(faces)

    def rest_surface(self) -> tuple[Floats, Indices]:
        return self.surface()

    def cut_discs(self) -> tuple[Floats, Floats] | None:
        return None
