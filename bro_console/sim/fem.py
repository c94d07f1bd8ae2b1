"""Quasi-static tissue mechanics: Neo-Hookean FEM, gravity, floor contact, Dirichlet pins (SPEC section 7).

The settled state minimises the total potential energy over the free node positions x::

    E(x) = sum_tets V psi(F(x))  -  sum_nodes m_a g . x_a  +  k_c / 2 sum_free min(z_a, 0)^2

with the log-barrier Neo-Hookean psi of :mod:`bro_console.sim.fem_material`, lumped masses
m_a = density * (sum of adjacent tet volumes) / 4, and a frictionless quadratic penalty keeping free nodes
above the resection surface z = 0. Pinned nodes (attachment-disc nodes at rest, the grasped patch on
its commanded pose) are Dirichlet conditions and are returned exactly at their prescribed positions.

Newton's method on the free dofs, vectorised over all tets (numba kernels in
:mod:`bro_console.sim.fem_material`):
- Hessian: per-tet 12x12 blocks, either exact (closed form) or projected to positive semi-definite by
  clamping the analytic eigenvalues of dP/dF. The projected one is used until full Newton steps shrink
  the residual by at least half, then the exact one (quadratic convergence; if its free block is not
  positive definite the projected one is used for that iteration).
- Assembly: one ``np.bincount`` scatter into a CSR pattern fixed at construction; the free-free block is
  solved by LAPACK banded Cholesky after a reverse Cuthill-McKee ordering cached per pinned set.
- Line search: the step is capped at 0.8 of the largest step keeping every J > 0
  (:mod:`bro_console.sim.fem_step`), so no tet can invert; Armijo backtracking requires the energy to
  drop; a full step that gains far more than the quadratic model predicts is doubled while the energy
  keeps falling (a soft mode such as a flap folding over needs long steps).
- Moving pins: while pins still have to travel (a load step just moved them), the step carries them
  along with the linearised response of the free nodes, limited only by feasibility.
- Converged when the pins are in place and the largest free-node force norm is below ``tol_residual_n``.
- Load stepping (:meth:`QuasiStaticSolver.solve_trajectory`) warm-starts each step from a secant
  extrapolation of the previous two states; every settled step is returned (animation frames).
BLAS runs single-threaded inside the solves (tiny factorisations, bit-reproducible results).

API::

    solver = QuasiStaticSolver(mesh, NeoHookeanMaterial(1000.0), SolverSettings())
    result = solver.solve(pinned, pinned_positions, initial)          # -> SolveResult
    frames = solver.solve_trajectory(pinned, path, n_steps, initial)  # -> list[SolveResult], frames s = k / n
    path = linear_path(start_positions, end_positions)                # s in [0, 1] -> (k, 3)

Failures (no convergence, NaN, non-finite pins, an inverted initial state) raise
:class:`bro_console.sim.errors.SimulationError`; shapes that do not match raise ValueError.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.sparse.csgraph import reverse_cuthill_mckee
from threadpoolctl import threadpool_limits

from bro_console.sim.errors import SimulationError
from bro_console.sim.fem_material import (
    NeoHookeanMaterial,
    element_energies,
    element_gradients,
    element_hessians,
    shape_gradients,
)
from bro_console.sim.fem_step import max_feasible_step
from bro_console.sim.mesh import TetMesh

__all__ = [
    "NeoHookeanMaterial",
    "QuasiStaticSolver",
    "SolveResult",
    "SolverSettings",
    "linear_path",
]

_FEASIBLE_FRACTION = 0.8  # of the largest step that keeps every J > 0
_ARMIJO = 1e-4
_MAX_BACKTRACKS = 40
_EXTRAPOLATE = 0.75  # of the linear prediction; an exact quadratic gains 0.5
_MAX_EXTRAPOLATION = 1024.0
_EXACT_CONTRACTION = 0.5


@dataclass(frozen=True)
class SolverSettings:
    """Quasi-static solver settings.

    Attributes:
        tol_residual_n: convergence tolerance on the largest free-node force norm, N.
        max_newton_iters: Newton iterations allowed per solve (per load step in a trajectory).
        contact_stiffness_n_per_m: floor penalty stiffness k_c per node, N/m (penetration ~ load / k_c).
        gravity_m_s2: (3,) gravitational acceleration, m/s^2, scene frame.
    """

    tol_residual_n: float = 1e-5
    max_newton_iters: int = 200
    contact_stiffness_n_per_m: float = 1e4
    gravity_m_s2: tuple[float, float, float] = (0.0, 0.0, -9.81)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.tol_residual_n) and self.tol_residual_n > 0.0):
            raise ValueError(f"tol_residual_n must be positive, got {self.tol_residual_n}")
        if int(self.max_newton_iters) != self.max_newton_iters or self.max_newton_iters < 1:
            raise ValueError(f"max_newton_iters must be a positive integer, got {self.max_newton_iters}")
        if not (np.isfinite(self.contact_stiffness_n_per_m) and self.contact_stiffness_n_per_m >= 0.0):
            raise ValueError(f"contact_stiffness_n_per_m must be >= 0, got {self.contact_stiffness_n_per_m}")
        if len(self.gravity_m_s2) != 3 or not np.all(np.isfinite(self.gravity_m_s2)):
            raise ValueError(f"gravity_m_s2 must be 3 finite numbers, got {self.gravity_m_s2}")


@dataclass
class SolveResult:
    """One settled state.

    Attributes:
        positions: (V, 3) float64 node positions, metres, scene frame; pinned nodes exactly as prescribed.
        residual_n: largest free-node force norm at the returned state, N.
        newton_iterations: Newton iterations this solve took.
        inverted_elements: number of tets with det F <= 0 (0 by construction).
        energy_j: total potential energy E(x), J.
        min_jacobian: smallest det F over the tets.
    """

    positions: np.ndarray
    residual_n: float
    newton_iterations: int
    inverted_elements: int
    energy_j: float
    min_jacobian: float


def linear_path(start_positions: np.ndarray, end_positions: np.ndarray) -> Callable[[float], np.ndarray]:
    """Straight-line pin path s -> (1 - s) start + s end; start/end (k, 3) metres."""
    start = np.array(start_positions, dtype=np.float64)
    end = np.array(end_positions, dtype=np.float64)
    if start.shape != end.shape or start.ndim != 2 or start.shape[1] != 3:
        raise ValueError(f"start_positions and end_positions must both be (k, 3), got {start.shape}, {end.shape}")
    return lambda s: (1.0 - s) * start + s * end


class _FreeSystem:
    """The free-free block for one pinned set: where each pattern entry goes in a banded Cholesky."""

    def __init__(self, pattern: sp.csr_matrix, free_dofs: np.ndarray) -> None:
        marker = pattern.copy()
        marker.data = np.arange(1, marker.nnz + 1, dtype=np.float64)
        sub = marker[free_dofs][:, free_dofs].tocsr()
        source = sub.data.astype(np.int64) - 1  # position in the full pattern's data
        if free_dofs.size:
            order = reverse_cuthill_mckee(sub, symmetric_mode=True).astype(np.int64)
        else:
            order = np.zeros(0, dtype=np.int64)
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        rows = rank[np.repeat(np.arange(sub.shape[0]), np.diff(sub.indptr))]
        cols = rank[sub.indices]
        lower = rows >= cols
        self.free_dofs = free_dofs
        self.order = order
        self.source = source[lower]
        self.band_rows = rows[lower] - cols[lower]
        self.band_cols = cols[lower]
        self.bandwidth = int(self.band_rows.max()) if self.band_rows.size else 0

    def solve(self, data: np.ndarray, extra_diagonal: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Solve (K_ff + diag(extra) + eps I) y = rhs; data: full-pattern values, extra (n_free,).

        eps = 1e-8 mean(diag K_ff) keeps modes no pin or contact holds (a free body's horizontal
        translation) solvable; their right-hand side is zero, so the step does not move along them.
        """
        n = self.free_dofs.size
        band = np.zeros((self.bandwidth + 1, n))
        band[self.band_rows, self.band_cols] = data[self.source]
        band[0, :] += extra_diagonal[self.order] + 1e-8 * band[0, :].mean()
        factor = scipy.linalg.cholesky_banded(band, lower=True, check_finite=False)  # LinAlgError if not PD
        out = np.empty(n)
        out[self.order] = scipy.linalg.cho_solve_banded((factor, True), rhs[self.order], check_finite=False)
        return out


class QuasiStaticSolver:
    """Quasi-static Neo-Hookean solver for one mesh and material (see the module docstring)."""

    def __init__(self, mesh: TetMesh, material: NeoHookeanMaterial, settings: SolverSettings = SolverSettings()) -> None:
        self.mesh = mesh
        self.material = material
        self.settings = settings
        self._mu, self._lam = material.mu, material.lam
        self._g, self._volumes = shape_gradients(mesh.nodes[mesh.tets])
        n = mesh.n_nodes
        mass = np.bincount(mesh.tets.ravel(), weights=np.repeat(self._volumes / 4.0, 4), minlength=n)
        self.node_mass_kg = material.density_kg_m3 * mass
        self._gravity_force = self.node_mass_kg[:, None] * np.asarray(settings.gravity_m_s2)[None, :]
        dofs = (3 * mesh.tets[:, :, None] + np.arange(3)).reshape(-1, 12)
        self._elem_dofs = dofs
        rows = np.broadcast_to(dofs[:, :, None], (dofs.shape[0], 12, 12)).ravel()
        cols = np.broadcast_to(dofs[:, None, :], (dofs.shape[0], 12, 12)).ravel()
        keys, self._scatter = np.unique(rows * (3 * n) + cols, return_inverse=True)
        self._scatter = self._scatter.ravel()
        key_rows = keys // (3 * n)
        indptr = np.concatenate([[0], np.cumsum(np.bincount(key_rows, minlength=3 * n))])
        self._pattern = sp.csr_matrix(
            (np.zeros(keys.shape[0]), keys % (3 * n), indptr), shape=(3 * n, 3 * n)
        )
        self._free_cache: dict[bytes, _FreeSystem] = {}

    # ------------------------------------------------------------------ energy and derivatives
    def energy(self, positions: np.ndarray, pinned: np.ndarray) -> float:
        """Total potential energy E(x) in J; positions (V, 3) metres, pinned (k,) nodes the floor ignores."""
        return self._energy(np.asarray(positions, dtype=np.float64), self._contact_mask(pinned))

    def gradient(self, positions: np.ndarray, pinned: np.ndarray) -> np.ndarray:
        """dE/dx (V, 3) in N (minus the nodal forces); positions (V, 3) metres, pinned (k,) node indices."""
        return self._gradient(np.asarray(positions, dtype=np.float64), self._contact_mask(pinned))

    def min_jacobian(self, positions: np.ndarray) -> float:
        """Smallest det F over all tets for positions (V, 3)."""
        return float(self._jacobians(positions).min())

    def _contact_mask(self, pinned: np.ndarray) -> np.ndarray:
        contact = np.ones(self.mesh.n_nodes, dtype=bool)
        contact[np.asarray(pinned, dtype=np.int64)] = False
        return contact

    def _energy(self, positions: np.ndarray, contact: np.ndarray) -> float:
        elastic = element_energies(positions, self.mesh.tets, self._g, self._volumes, self._mu, self._lam).sum()
        z = np.minimum(positions[contact, 2], 0.0)
        return float(
            elastic
            - np.sum(self._gravity_force * positions)
            + 0.5 * self.settings.contact_stiffness_n_per_m * np.dot(z, z)
        )

    def _gradient(self, positions: np.ndarray, contact: np.ndarray) -> np.ndarray:
        ge = element_gradients(positions, self.mesh.tets, self._g, self._volumes, self._mu, self._lam)
        grad = np.bincount(self._elem_dofs.ravel(), weights=ge.ravel(), minlength=3 * self.mesh.n_nodes)
        grad = grad.reshape(-1, 3) - self._gravity_force
        grad[contact, 2] += self.settings.contact_stiffness_n_per_m * np.minimum(positions[contact, 2], 0.0)
        return grad

    # ------------------------------------------------------------------ solves
    def solve(self, pinned: np.ndarray, pinned_positions: np.ndarray, initial: np.ndarray) -> SolveResult:
        """Settle the tissue with the pinned nodes at their prescribed positions.

        Args:
            pinned: (k,) int node indices held fixed (disc nodes, grasped patch); k may be 0.
            pinned_positions: (k, 3) float64 prescribed positions of those nodes, metres, scene frame.
            initial: (V, 3) float64 start state (warm start), metres; no tet may be inverted in it. The
                pins travel from initial[pinned] to pinned_positions within the solve.
        Returns:
            The settled state; raises SimulationError if it cannot be reached.
        """
        x = self._validate_initial(initial)
        pinned, target = self._validate_pins(pinned, pinned_positions)
        with threadpool_limits(limits=1, user_api="blas"):  # tiny factorisations; bit-reproducible
            return self._solve(pinned, target, x)

    def solve_trajectory(
        self,
        pinned: np.ndarray,
        path: Callable[[float], np.ndarray],
        n_steps: int,
        initial: np.ndarray,
        on_step: Callable[[int, int, np.ndarray], None] | None = None,
    ) -> list[SolveResult]:
        """Load stepping: settle at path(k / n_steps) for k = 1 .. n_steps, each step warm-started.

        Args:
            pinned: (k,) int node indices held fixed.
            path: s in [0, 1] -> (k, 3) pinned positions, metres (e.g. :func:`linear_path`, or the grasp
                carried along an arc). path(0) should match initial[pinned].
            n_steps: number of load steps (>= 1); every settled step is returned (animation frames).
            initial: (V, 3) start state, metres.
            on_step: called as ``on_step(k, n_steps, positions)`` as soon as load step k has settled (a
                viewer can show the motion while the solve goes on).
        Returns:
            n_steps SolveResults in order; the last one is the settled end state.
        """
        if int(n_steps) != n_steps or n_steps < 1:
            raise ValueError(f"n_steps must be a positive integer, got {n_steps}")
        x = self._validate_initial(initial)
        results: list[SolveResult] = []
        previous: np.ndarray | None = None
        with threadpool_limits(limits=1, user_api="blas"):
            for k in range(1, int(n_steps) + 1):
                pinned_k, target = self._validate_pins(pinned, path(k / n_steps))
                start = x
                if previous is not None:
                    # Secant predictor along the load path: extrapolate the free nodes, place the pins.
                    predicted = 2.0 * x - previous
                    predicted[pinned_k] = target
                    if self.min_jacobian(predicted) > 0.0:
                        start = predicted
                result = self._solve(pinned_k, target, start.copy())
                results.append(result)
                if on_step is not None:
                    on_step(k, int(n_steps), result.positions)
                previous, x = x, result.positions
        return results

    # ------------------------------------------------------------------ internals
    def _validate_initial(self, initial: np.ndarray) -> np.ndarray:
        x = np.array(initial, dtype=np.float64)
        if x.shape != (self.mesh.n_nodes, 3):
            raise ValueError(f"initial must have shape ({self.mesh.n_nodes}, 3), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise SimulationError("initial positions contain NaN or inf")
        return x

    def _validate_pins(self, pinned: np.ndarray, pinned_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.mesh.n_nodes
        pinned = np.asarray(pinned)
        if pinned.ndim != 1 or (pinned.size and not np.issubdtype(pinned.dtype, np.integer)):
            raise ValueError(f"pinned must be a 1-D integer array, got shape {pinned.shape} dtype {pinned.dtype}")
        pinned = pinned.astype(np.int64)
        if pinned.size and (pinned.min() < 0 or pinned.max() >= n):
            raise ValueError(f"pinned must index nodes in [0, {n}), got [{pinned.min()}, {pinned.max()}]")
        if np.unique(pinned).size != pinned.size:
            raise ValueError("pinned must not repeat a node")
        target = np.asarray(pinned_positions, dtype=np.float64)
        if target.shape != (pinned.size, 3):
            raise ValueError(f"pinned_positions must have shape ({pinned.size}, 3), got {target.shape}")
        if not np.all(np.isfinite(target)):
            raise SimulationError("pinned_positions contain NaN or inf")
        return pinned, target

    def _jacobians(self, positions: np.ndarray) -> np.ndarray:
        e = positions[self.mesh.tets]
        return np.linalg.det(e[:, 1:] - e[:, :1]) / (6.0 * self._volumes)

    def _free_system(self, pinned: np.ndarray) -> _FreeSystem:
        key = np.sort(pinned).tobytes()
        if key not in self._free_cache:
            if len(self._free_cache) >= 16:
                self._free_cache.clear()
            free_nodes = np.setdiff1d(np.arange(self.mesh.n_nodes), pinned)
            free_dofs = (3 * free_nodes[:, None] + np.arange(3)).ravel()
            self._free_cache[key] = _FreeSystem(self._pattern, free_dofs)
        return self._free_cache[key]

    def _result(self, x: np.ndarray, residual: float, iterations: int, contact: np.ndarray) -> SolveResult:
        j = self._jacobians(x)
        return SolveResult(
            positions=x,
            residual_n=residual,
            newton_iterations=iterations,
            inverted_elements=int(np.count_nonzero(j <= 0.0)),
            energy_j=self._energy(x, contact),
            min_jacobian=float(j.min()),
        )

    def _solve(self, pinned: np.ndarray, target: np.ndarray, x: np.ndarray) -> SolveResult:
        settings = self.settings
        if self.min_jacobian(x) <= 0.0:
            raise SimulationError("the initial state has inverted tets (det F <= 0)")
        n = self.mesh.n_nodes
        contact = self._contact_mask(pinned)
        system = self._free_system(pinned)
        free_nodes = contact  # the floor acts on exactly the free nodes
        free_dofs = system.free_dofs
        step_pins = target - x[pinned]
        moving = bool(np.any(step_pins != 0.0))
        energy = self._energy(x, contact)
        residual = previous_residual = np.inf
        exact = False
        for iteration in range(settings.max_newton_iters + 1):
            grad = self._gradient(x, contact)
            residual = float(np.sqrt((grad[free_nodes] ** 2).sum(axis=1)).max()) if free_dofs.size else 0.0
            if not np.isfinite(residual):
                raise SimulationError(f"non-finite forces at Newton iteration {iteration}")
            if not moving and residual < settings.tol_residual_n:
                return self._result(x, residual, iteration, contact)
            if iteration == settings.max_newton_iters:
                break
            dx = np.zeros((n, 3))
            dx[pinned] = step_pins
            if free_dofs.size:
                dx.ravel()[free_dofs] = self._newton_direction(x, grad, dx, system, contact, moving, exact)
            cap = _FEASIBLE_FRACTION * max_feasible_step(x, dx, self.mesh.tets, _MAX_EXTRAPOLATION / _FEASIBLE_FRACTION)
            alpha = min(1.0, cap)
            if moving:
                x = x + alpha * dx
                if alpha == 1.0:
                    x[pinned] = target
                    moving = False
                step_pins = target - x[pinned]
                energy = self._energy(x, contact)
                continue
            slope = float(np.dot(grad.ravel()[free_dofs], dx.ravel()[free_dofs]))
            alpha, x, energy = self._line_search(x, dx, energy, slope, alpha, cap, contact, iteration, residual)
            # Exact Hessian while full steps shrink the residual fast (quadratic convergence near the
            # minimum); the projected one otherwise: it takes longer steps across snap-throughs.
            exact = alpha >= 1.0 and residual < _EXACT_CONTRACTION * previous_residual
            previous_residual = residual
        raise SimulationError(
            f"no convergence in {settings.max_newton_iters} Newton iterations: residual {residual:.3e} N "
            f"> tol {settings.tol_residual_n:.1e} N" + (" with pins not yet in place" if moving else "")
        )

    def _line_search(
        self,
        x: np.ndarray,
        dx: np.ndarray,
        energy: float,
        slope: float,
        alpha: float,
        cap: float,
        contact: np.ndarray,
        iteration: int,
        residual: float,
    ) -> tuple[float, np.ndarray, float]:
        """Armijo backtracking from alpha; returns (alpha, x + alpha dx, E there).

        When the full step gains much more than the quadratic model predicts (slope / 2), the energy is
        still falling steeply along dx (a soft mode: the tissue folding over or sliding on the floor), so
        the step is doubled while the energy keeps dropping, up to the feasibility cap.
        """
        for _ in range(_MAX_BACKTRACKS):
            trial = x + alpha * dx
            trial_energy = self._energy(trial, contact)
            if trial_energy <= energy + _ARMIJO * alpha * slope:
                break
            alpha *= 0.5
        else:
            raise SimulationError(f"line search failed at Newton iteration {iteration} (residual {residual:.3e} N)")
        if alpha == 1.0 and trial_energy - energy < _EXTRAPOLATE * slope:
            while 2.0 * alpha <= min(cap, _MAX_EXTRAPOLATION):
                longer = x + 2.0 * alpha * dx
                longer_energy = self._energy(longer, contact)
                if longer_energy >= trial_energy:
                    break
                alpha, trial, trial_energy = 2.0 * alpha, longer, longer_energy
        return alpha, trial, trial_energy

    def _newton_direction(
        self,
        x: np.ndarray,
        grad: np.ndarray,
        dx: np.ndarray,
        system: _FreeSystem,
        contact: np.ndarray,
        moving: bool,
        exact: bool,
    ) -> np.ndarray:
        """Free-dof step solving K_ff dx_f = -(g_f + K_fp dx_p).

        K is the exact Hessian when ``exact`` and its free block is positive definite (near a minimum,
        where projected Newton would only converge linearly), else the eigenvalue-projected Hessian.
        """
        free_dofs = system.free_dofs
        floor = np.zeros((self.mesh.n_nodes, 3))
        floor[contact & (x[:, 2] <= 0.0), 2] = self.settings.contact_stiffness_n_per_m
        floor_free = floor.ravel()[free_dofs]
        for project in (False, True) if exact else (True,):
            he = element_hessians(x, self.mesh.tets, self._g, self._volumes, self._mu, self._lam, project=project)
            data = np.bincount(self._scatter, weights=he.ravel(), minlength=self._pattern.nnz)
            rhs = -grad.ravel()[free_dofs]
            if moving:  # K_fp dx_p, element by element
                coupled = np.einsum("tpq,tq->tp", he, dx.ravel()[self._elem_dofs])
                rhs -= np.bincount(self._elem_dofs.ravel(), weights=coupled.ravel(), minlength=dx.size)[free_dofs]
            try:
                step = system.solve(data, floor_free, rhs)
            except np.linalg.LinAlgError as err:
                if project:
                    raise SimulationError(f"the projected Newton matrix is not positive definite: {err}") from err
                continue
            if not np.all(np.isfinite(step)):
                raise SimulationError("the Newton step is not finite")
            return step
        raise AssertionError("unreachable: the projected pass returns or raises")
