"""A simulated dissection: scene + mechanics + camera + incision behind one object the loop drives.

Typical step of Algorithm 1::

    sim = SimulatedDissection.sample(load_scene_config("box"), seed=3)
    result = sim.retract(plane)          # grasp, lift, settle
    frame = sim.observe()                # RGBDFrame of the retracted tissue
    labels = sim.labels()                # ground truth {0, 1, 2} for the classifier
    sim.release()                        # back to rest
    cut = sim.incise(candidate_points)   # removes the discs hit, unpins their nodes

The arm (or any other occluder) can be set with :attr:`SimulatedDissection.occluders`; it then blocks the
camera in ``observe``, ``cloud``, ``visible`` and ``labels``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.core.retraction import RetractionPlane
from bro_console.sim.camera import SimCamera, TriangleMesh
from bro_console.sim.config import SceneConfig
from bro_console.sim.incision import IncisionResult, incise
from bro_console.sim.labels import attachment_truth, classifier_labels
from bro_console.sim.mechanics import FrameCallback, RetractionResult, TissueMechanics
from bro_console.sim.scene import Scene


class SimulatedDissection:
    """The simulated surgical scene.

    Args:
        scene: a sampled :class:`Scene`.
        occluders: extra meshes (the arm) that block the camera.
    """

    def __init__(self, scene: Scene, occluders: Sequence[TriangleMesh] = ()) -> None:
        self.scene = scene
        self.camera = SimCamera.from_config(scene.config.camera)
        self.mechanics = TissueMechanics(scene)
        self.occluders: tuple[TriangleMesh, ...] = tuple(occluders)
        self.last_retraction: RetractionResult | None = None
        self._faces = scene.mesh.surface_faces()

    @classmethod
    def sample(cls, config: SceneConfig, seed: int) -> "SimulatedDissection":
        """A dissection of ``Scene.sample(config, seed)``."""
        return cls(Scene.sample(config, seed))

    @property
    def query_points(self) -> np.ndarray:
        """(N, 3) float64 query grid, metres, scene frame (z = 0)."""
        return self.scene.query_points

    def tissue_centre(self) -> np.ndarray:
        """(2,) the centre of the query points under the tissue's rest footprint, metres: the point the
        paper's "centre" retraction planes pass through (SPEC section 5)."""
        points = self.query_points[self.scene.in_footprint(self.query_points)]
        return (points if points.shape[0] else self.query_points)[:, :2].mean(axis=0)

    @property
    def active_discs(self) -> tuple[int, ...]:
        """Indices of the discs still attached."""
        return self.mechanics.active_discs

    @property
    def discs_left(self) -> int:
        """Number of attachment discs still attached."""
        return len(self.mechanics.active_discs)

    @property
    def positions(self) -> np.ndarray:
        """(V, 3) float64 current node positions, metres, scene frame."""
        return self.mechanics.positions

    def disc_geometry(self, indices: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """Centres (k, 3) on z = 0 and radii (k,) of the scene's discs ``indices``, metres."""
        discs = [self.scene.discs[int(i)] for i in indices]
        centres = np.array([[*d.centre[:2], 0.0] for d in discs]).reshape(-1, 3)
        return centres, np.array([d.radius_m for d in discs], dtype=np.float64)

    def cut_discs(self) -> tuple[int, ...]:
        """Indices of the discs no longer attached (cut)."""
        return tuple(i for i in range(len(self.scene.discs)) if i not in self.active_discs)

    def surface(self) -> TriangleMesh:
        """The current tissue surface: (vertices (V, 3), triangles (F, 3))."""
        return self.mechanics.positions, self._faces

    def retract(self, plane: RetractionPlane, angle: float = np.pi / 2,
                should_abort: Callable[[], bool] | None = None,
                on_frame: FrameCallback | None = None) -> RetractionResult:
        """Retract about ``plane`` (see :meth:`TissueMechanics.retract`); the tissue stays retracted."""
        self.last_retraction = self.mechanics.retract(plane, angle, should_abort, on_frame)
        return self.last_retraction

    def release(self) -> None:
        """Let go of the tissue: back to rest."""
        self.mechanics.release()
        self.last_retraction = None

    def observe(self, timestamp_s: float = 0.0) -> RGBDFrame:
        """The camera's RGB-D frame of the current state."""
        return self.camera.render(self.surface(), self.occluders, timestamp_s=timestamp_s)

    def cloud(self) -> np.ndarray:
        """(n, 3) float64 partial point cloud P_t of the current state, metres, scene frame."""
        return self.camera.cloud(self.observe())

    def visible(self) -> np.ndarray:
        """(N,) bool: query points the camera sees in the current state."""
        return self.camera.visible(self.query_points, self.surface(), self.occluders)

    def _disc_points(self) -> list[np.ndarray]:
        return [self.scene.discs[i].point_indices for i in self.active_discs]

    def labels(self) -> np.ndarray:
        """(N,) int64 ground-truth classifier labels in {0, 1, 2} (:mod:`bro_console.sim.labels`)."""
        return classifier_labels(self.visible(), self._disc_points())

    def truth(self) -> np.ndarray:
        """(N,) int64 plain attachment map y_t in {0, 1}, ignoring visibility."""
        return attachment_truth(self.query_points.shape[0], self._disc_points())

    def incise(self, candidate_points: np.ndarray) -> IncisionResult:
        """Cut at ``candidate_points`` (n, 2|3), metres: remove every disc hit, unpin its nodes."""
        result = incise(self.scene.discs, self.active_discs, candidate_points)
        self.mechanics.detach(result.removed)
        return result
