"""Retraction mechanics: grasp the lifted side's far edge and carry it along the goal-shape arc.

Fold line: the paper's goal shape rotates the lifted side (d >= 0, d = a x + b y - c) 90 degrees about the
plane's line on S. For tissue 1-1.5 cm thick, a fold exactly there pushes the bend's material (about one
thickness of it) out over the first centimetre of the lifted side and hides q* there (measured: q* visible
in 62 % of disc-free planned retractions). So the fold line is set back by ``fold_setback_thicknesses``
(default 1) tissue thicknesses t into the non-lifted side: the goal shape is taken about the plane
d = -t (the same normal, offset c - t); the bend then lies behind the plane's line and the lifted side is
exposed (100 % / 96 % visible, see the report). ``fold_setback_thicknesses = 0`` gives the paper's goal
shape exactly.

Grasp region (the design the issue leaves to us): the *top-surface* nodes (nodes of boundary faces whose
outward normal points up, n_z > 0.5) on the folded side whose distance d from the fold line is at least
d_max - max(``grasp_band_m``, ``grasp_band_fraction`` d_max), d_max the largest such d: a band along the
far edge of the flap as wide as half the flap, like a broad retractor closed on the edge. A narrow band
lets the flap hang from a corner (oblique planes on a BOX) or buckle under its own weight (E about 1 kPa,
rho g L about 1 kPa) over q*; half the flap keeps it up.

Motion: the grasped nodes follow the goal shape's arc, x_g(s) = goal_shape(X_g, fold, s * angle) for
load parameter s = k / n (k = 1..n, n = ``load_steps``), X_g their rest positions: at s = 1 the patch is
exactly on the (set-back) goal shape. The remaining attachment discs' nodes stay pinned at rest; gravity
and the frictionless floor act on everything else; each load step is a quasi-static Neo-Hookean solve
(:class:`bro_console.sim.fem.QuasiStaticSolver`), and the load steps double as animation frames.

Release: letting go lays the tissue back on the surface; with pins only at rest positions, the released
state is the rest state, so :meth:`TissueMechanics.release` resets to it (and the next retraction starts
from rest, so 20 steps can run in any order).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from bro_console.core.retraction import RetractionPlane, goal_shape
from bro_console.sim.config import MechanicsConfig
from bro_console.sim.errors import RetractionAborted, SimulationError
from bro_console.sim.fem import NeoHookeanMaterial, QuasiStaticSolver, SolveResult, SolverSettings
from bro_console.sim.mesh import TetMesh
from bro_console.sim.scene import Scene

_TOP_NORMAL_Z = 0.5

FrameCallback = Callable[[int, int, np.ndarray], None]
"""``on_frame(k, n, positions)``: load step k of n has settled; positions (V, 3) metres (do not modify)."""


@dataclass(frozen=True, eq=False)
class RetractionResult:
    """Outcome of one retraction.

    Attributes:
        plane: the retraction plane; angle: the commanded rotation, radians.
        fold: the fold line actually rotated about: ``plane`` moved back by the setback.
        positions: (V, 3) float64 settled node positions, metres, scene frame.
        frames: the load-step states (each (V, 3)), in order; the last equals ``positions``
            (``load_steps`` of them, twice as many when the solve needed its retry).
        grasp_nodes: (g,) int64 grasped node indices; grasp_targets: (g, 3) their commanded positions.
        grasp_error_m: largest distance of a grasped node from its commanded position.
        residual_n: largest free-node force norm of the final solve, N.
        inverted_elements: number of tets with non-positive volume in ``positions``.
        seconds: wall-clock time of the solve.
        max_pin_drift_m: largest displacement of a disc node from its rest position.
    """

    plane: RetractionPlane
    angle: float
    fold: RetractionPlane
    positions: np.ndarray
    frames: tuple[np.ndarray, ...]
    grasp_nodes: np.ndarray
    grasp_targets: np.ndarray
    grasp_error_m: float
    residual_n: float
    inverted_elements: int
    seconds: float
    max_pin_drift_m: float


def top_surface_nodes(mesh: TetMesh) -> np.ndarray:
    """(k,) int64 nodes of the boundary faces whose outward normal has z component > 0.5."""
    faces = mesh.surface_faces()
    x = mesh.nodes[faces]
    normals = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    up = normals[:, 2] > _TOP_NORMAL_Z * np.linalg.norm(normals, axis=1)
    return np.unique(faces[up])


def grasp_region(mesh: TetMesh, plane: RetractionPlane, band_m: float, band_fraction: float = 0.0) -> np.ndarray:
    """The grasped nodes: top-surface nodes on the lifted side with d >= d_max - max(band_m, band_fraction
    d_max), d the signed distance from ``plane`` and d_max its largest value there (module docstring).

    Raises:
        ValueError: the plane lifts no top-surface node.
    """
    top = top_surface_nodes(mesh)
    d = plane.signed_distance(mesh.nodes[top])
    if not np.any(d >= 0.0):
        raise ValueError(f"plane: {plane.as_tuple()} lifts no tissue")
    d_max = float(d.max())
    return np.sort(top[d >= d_max - max(band_m, band_fraction * d_max)])


def inverted_elements(mesh: TetMesh, positions: np.ndarray) -> int:
    """Number of tets whose signed volume at ``positions`` (V, 3) is <= 0."""
    x = positions[mesh.tets]
    return int(np.count_nonzero(np.linalg.det(x[:, 1:] - x[:, :1]) <= 0.0))


class TissueMechanics:
    """The tissue's mechanical state: current positions, the discs still pinned, retract / release.

    Args:
        scene: the sampled scene (mesh, material, discs).
        config: solver and grasp settings (default: the scene's).
    """

    def __init__(self, scene: Scene, config: MechanicsConfig | None = None) -> None:
        self.scene = scene
        self.config = scene.config.mechanics if config is None else config
        self.material = NeoHookeanMaterial(scene.youngs_modulus_pa, scene.poisson_ratio, scene.density_kg_m3)
        self.solver = self._solver(self.config.max_newton_iterations)
        self._retry_solver: QuasiStaticSolver | None = None
        self.rest = scene.mesh.nodes.copy()
        self.positions = self.rest.copy()
        self.active_discs: tuple[int, ...] = tuple(range(len(scene.discs)))

    def _solver(self, max_newton_iterations: int) -> QuasiStaticSolver:
        settings = SolverSettings(
            tol_residual_n=self.config.tolerance_n,
            max_newton_iters=max_newton_iterations,
            contact_stiffness_n_per_m=self.config.contact_stiffness_n_m,
            gravity_m_s2=(0.0, 0.0, -self.config.gravity_m_s2),
        )
        return QuasiStaticSolver(self.scene.mesh, self.material, settings)

    def _solve(self, pinned: np.ndarray, path: Callable[[float], np.ndarray],
               on_frame: FrameCallback | None = None) -> list[SolveResult]:
        """Load-stepped solve; on failure, one retry with twice the load steps and Newton iterations
        (about 1 retraction in 100 of the planner's random planes needs it; its frames start again
        from rest)."""
        try:
            return self.solver.solve_trajectory(pinned, path, self.config.load_steps, self.rest.copy(), on_frame)
        except SimulationError:
            if self._retry_solver is None:
                self._retry_solver = self._solver(2 * self.config.max_newton_iterations)
            return self._retry_solver.solve_trajectory(pinned, path, 2 * self.config.load_steps, self.rest.copy(),
                                                       on_frame)

    def pinned_disc_nodes(self) -> np.ndarray:
        """(p,) int64 nodes pinned by the discs still attached."""
        nodes = [self.scene.discs[i].node_indices for i in self.active_discs]
        return np.unique(np.concatenate(nodes)) if nodes else np.zeros(0, dtype=np.int64)

    def detach(self, discs: Iterable[int]) -> None:
        """Unpin the given discs (after an incision); takes effect at the next retraction."""
        removed = set(int(i) for i in discs)
        self.active_discs = tuple(i for i in self.active_discs if i not in removed)

    def retract(
        self, plane: RetractionPlane, angle: float = np.pi / 2, should_abort: Callable[[], bool] | None = None,
        on_frame: FrameCallback | None = None,
    ) -> RetractionResult:
        """Grasp the lifted side's far edge and carry it ``angle`` radians up the goal-shape arc.

        Args:
            should_abort: polled before every load step; when it returns True the retraction stops
                there (an emergency stop) and the tissue keeps its previous state.
            on_frame: called as ``on_frame(k, n, positions)`` as each load step settles (streaming).

        Raises:
            ValueError: the plane lifts no tissue, or the angle is outside (0, pi].
            bro_console.sim.errors.SimulationError: a load step failed to converge, also on the retry.
            bro_console.sim.errors.RetractionAborted: ``should_abort`` said stop.
        """
        if not (np.isfinite(angle) and 0.0 < angle <= np.pi):
            raise ValueError(f"angle must be in (0, pi], got {angle}")
        discs = self.pinned_disc_nodes()
        setback = self.config.fold_setback_thicknesses * self.scene.thickness_m
        fold = RetractionPlane(plane.normal, plane.offset - setback)
        band = grasp_region(self.scene.mesh, fold, self.config.grasp_band_m, self.config.grasp_band_fraction)
        grasp = np.setdiff1d(band, discs)
        pinned = np.concatenate([discs, grasp])
        rest_discs, rest_grasp = self.rest[discs], self.rest[grasp]

        def path(s: float) -> np.ndarray:
            if should_abort is not None and should_abort():
                raise RetractionAborted(f"retraction stopped at {s:.0%} of the arc")
            return np.vstack([rest_discs, goal_shape(rest_grasp, fold, s * angle)])

        start = time.perf_counter()
        steps = self._solve(pinned, path, on_frame)
        seconds = time.perf_counter() - start
        positions = steps[-1].positions
        targets = path(1.0)[discs.size :]
        self.positions = positions.copy()
        drift = np.linalg.norm(positions[discs] - rest_discs, axis=1).max() if discs.size else 0.0
        return RetractionResult(
            plane=plane,
            angle=float(angle),
            fold=fold,
            positions=positions,
            frames=tuple(step.positions for step in steps),
            grasp_nodes=grasp,
            grasp_targets=targets,
            grasp_error_m=float(np.linalg.norm(positions[grasp] - targets, axis=1).max()),
            residual_n=float(steps[-1].residual_n),
            inverted_elements=inverted_elements(self.scene.mesh, positions),
            seconds=seconds,
            max_pin_drift_m=float(drift),
        )

    def release(self) -> None:
        """Let go: the tissue lies back at rest (see the module docstring)."""
        self.positions = self.rest.copy()
