"""The SBHM's E-step without a d x d or u x u factorisation (issue 25): exact means, windowed variances.

Function-space view of the SBHM (paper Sec. "Sequential Bayesian Hilbert Map"). With the initial prior
w ~ N(0, sigma I) (bias weight first), the latent a(q) = w^T phi(q) is a Gaussian process with the kernel

    k(q, q') = sigma + k_g(q, q'),   k_g(q, q') = sigma sum_h exp(-gamma ||q - x_h||^2) exp(-gamma ||q' - x_h||^2),

and every update adds, at each distinct point j it saw, the Jaakkola bound's Gaussian pseudo-observation
exp(-w_j a_j^2 / 2 + t_j a_j) with w_j = 2 n_j lambda(xi_j), t_j = s_j - n_j / 2 (paper eqs. for m^new and
S^new). Since S_0^-1 = I / sigma and m_0 = 0, the posterior after any sequence of updates is exactly

    S^-1 = I / sigma + Phi_X^T diag(w) Phi_X,   S^-1 m = Phi_X^T t

over the distinct points X seen so far, w and t summed over the updates (earlier updates' xi fixed, as in
the paper's sequential update): GP regression on X with pseudo-targets t / w and noise variances 1 / w.

With H = (K_g + W^-1)^-1 = W^1/2 M_g^-1 W^1/2, M_g = I + W^1/2 K_g W^1/2 (K_g = k_g(X, X)), the bias
enters by Sherman-Morrison on sigma 1 1^T:

    x = H (t / w),  h = H 1,  v_b = 1 / (1 / sigma + 1^T h),  b = v_b 1^T x,  rho(q) = 1 - k_g(q, X) h,
    E a(q)   = k_g(q, X) x + rho(q) b,
    Var a(q) = [k_g(q, q) - k_g(q, X) H k_g(X, q)] + rho(q)^2 v_b.

x and h come from conjugate gradients on A = K_g + W^-1 (run as on M_g = W^1/2 A W^1/2, eigenvalues >= 1),
so the means, the bias terms and the cross-covariance nEI needs are exact to the solver's tolerance;
K_g v costs O(G^(D+1)) on the hinge lattice (per-axis kernels, no u x u matrix). Only the bracket, the RBF
part of the variance, is approximated: the bounding box of the hinges is cut into square tiles of side
``tile_m`` and each tile's bracket is computed from the pseudo-observations within ``halo_m`` of the tile
(its window), ignoring farther data. The windows' Cholesky factors also precondition the conjugate
gradients: additive Schwarz weighted by a smooth partition of unity, P = sum_w E_w D_w A_w^-1 D_w E_w^T
with sum_w D_w^2 = I and D_w falling to 0 across the halo (:func:`partition_of_unity`): 9 iterations from
zero on a 50 x 50 grid where the unweighted sum, which counts every point once per window holding it, took 24.
Cost per EM iteration: the tiles times one window factorisation plus the CG iterations times the
windows' triangular solves and one lattice product: linear in the number of points at a fixed tile and
halo.

The windowed variance is accurate where the posterior is local. Under the converged preset's prior
(sigma = 1) a 3 cm halo gives std errors below 1e-3 at gamma = 1e4 m^-2 on a 5 mm grid; under the paper's
sigma = 1e4 the posterior of an RBF this wide on this grid is a sharp low-pass of the data whose ringing
decays over many centimetres, and the windows err by 1e-2 to 1e-1 (benchmarks/bench_sbhm.py, the tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack, solve_triangular

_REACH_EXPONENT = 40.0  # exp(-40) ~ 4e-18: hinges farther from every point than sqrt(40 / gamma) are dropped


@dataclass(frozen=True)
class LocalSettings:
    """Tiles and halo of the windowed E-step.

    Attributes:
        tile_m: side of a tile, metres (points whose moments one window gives).
        halo_m: how far beyond its tile a window takes data, metres (the approximation's only parameter
            that sets the error; an RBF with gamma = 1e4 m^-2 has a prior correlation length of 1 cm).
        cg_tol: relative residual of the conjugate-gradient solves that give the exact mean.
        cg_max_iterations: their budget (exceeded: LinAlgError).
    """

    tile_m: float = 0.04
    halo_m: float = 0.03
    cg_tol: float = 1e-8
    cg_max_iterations: int = 2000

    def __post_init__(self) -> None:
        if not (self.tile_m > 0 and self.halo_m >= 0 and np.isfinite(self.tile_m + self.halo_m)):
            raise ValueError(f"LocalSettings: need tile_m > 0 and halo_m >= 0, got {self.tile_m}, {self.halo_m}")
        if not (0 < self.cg_tol < 1 and self.cg_max_iterations >= 1):
            raise ValueError("LocalSettings: need 0 < cg_tol < 1 and cg_max_iterations >= 1")


class PriorKernel:
    """The RBF part k_g(q, q') = sigma phi_rbf(q)^T phi_rbf(q') of the SBHM's initial prior kernel
    k = sigma + k_g (the bias weight adds the constant sigma; module docstring).

    Args:
        hinges: (M, D) hinge points, metres.  gamma: RBF width, m^-2.  sigma: prior variance of the weights.
    """

    def __init__(self, hinges: np.ndarray, gamma: float, sigma: float) -> None:
        self.hinges = np.asarray(hinges, dtype=np.float64)
        self.gamma, self.sigma = float(gamma), float(sigma)
        self.axes = lattice_axes(self.hinges)
        self.reach = float(np.sqrt(_REACH_EXPONENT / self.gamma))
        # Per lattice axis: F_k[l, h] = exp(-gamma (l_k - h_k)^2) over the axis' coordinates, and F_k F_k^T.
        self._axis_matrices = None if self.axes is None else [self._axis_features(axis, axis) for axis in self.axes]
        self._axis_kernels = None if self._axis_matrices is None else [f @ f.T for f in self._axis_matrices]

    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(len(a), len(b)) matrix k_g(a_i, b_j)."""
        lo = np.minimum(a.min(axis=0), b.min(axis=0)) - self.reach
        hi = np.maximum(a.max(axis=0), b.max(axis=0)) + self.reach
        if self.axes is not None:
            product = np.ones((a.shape[0], b.shape[0]))
            for k, axis in enumerate(self.axes):
                near = axis[(axis >= lo[k]) & (axis <= hi[k])]
                product *= self._axis_features(a[:, k], near) @ self._axis_features(b[:, k], near).T
            return self.sigma * product
        near = self.hinges[np.all((self.hinges >= lo) & (self.hinges <= hi), axis=1)]
        return self.sigma * (self._features(a, near) @ self._features(b, near).T)

    def diagonal(self, a: np.ndarray) -> np.ndarray:
        """k_g(q, q) for each row of ``a``."""
        if self.axes is not None:
            product = np.ones(a.shape[0])
            for k, axis in enumerate(self.axes):
                product *= np.sum(self._axis_features(a[:, k], axis) ** 2, axis=1)
            return self.sigma * product
        return self.sigma * np.sum(self._features(a, self.hinges) ** 2, axis=1)

    def lattice_index(self, points: np.ndarray) -> tuple[np.ndarray, ...] | None:
        """Per-axis lattice indices of ``points`` when every point is a hinge of the lattice, else None."""
        if self.axes is None:
            return None
        index = []
        for k, axis in enumerate(self.axes):
            i = np.clip(np.searchsorted(axis, points[:, k]), 0, len(axis) - 1)
            if not np.array_equal(axis[i], points[:, k]):
                return None
            index.append(i)
        return tuple(index)

    def lattice_matvec(self, index: tuple[np.ndarray, ...], values: np.ndarray) -> np.ndarray:
        """k_g(L, X) values over the whole lattice L, X the lattice points ``index``: values (n,) or (n, c)
        put on the lattice and multiplied by the per-axis kernels
        sum_h exp(-gamma (l_k - h_k)^2) exp(-gamma (x_k - h_k)^2) (O(c G^(D+1)), no u x u matrix); the result
        is indexed by lattice coordinates, then by column."""
        assert self._axis_kernels is not None
        return self.sigma * _lattice_product(self._axis_kernels, index, values)

    def lattice_block(self, a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> np.ndarray:
        """(len(a), len(b)) matrix k_g between lattice points given by per-axis indices a and b:
        sigma prod_k (F_k F_k^T)[a_k, b_k], read off the per-axis kernels."""
        assert self._axis_kernels is not None
        product = np.full((len(a[0]), len(b[0])), self.sigma)
        for kernel, i, j in zip(self._axis_kernels, a, b):
            product *= kernel[i][:, j]
        return product

    def weight_mean(self, points: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """sigma [1, Phi_rbf]^T alpha over the hinges: the weight-space mean behind dual coefficients alpha
        (points on the lattice: alpha put on it and multiplied by the per-axis F_k, O(G^(D+1)))."""
        index = self.lattice_index(points)
        if self.axes is not None and index is not None:
            assert self._axis_matrices is not None
            grid = _lattice_product(self._axis_matrices, index, alpha)
            rbf = self.sigma * _lattice_to_hinges(grid, self.axes, self.hinges)
        elif self.axes is not None:
            factors = [self._axis_features(points[:, k], axis) for k, axis in enumerate(self.axes)]
            if len(factors) == 2:  # one product, no (u, G, G) intermediate
                grid = factors[0].T @ (alpha[:, None] * factors[1])
            else:
                letters = "abcdefgh"[: len(factors)]
                grid = np.einsum(",".join(f"z{c}" for c in letters) + ",z->" + letters, *factors, alpha)
            rbf = self.sigma * _lattice_to_hinges(grid, self.axes, self.hinges)
        else:
            rbf = self.sigma * (self._features(points, self.hinges).T @ alpha)
        return np.concatenate([[self.sigma * float(np.sum(alpha))], rbf])

    def _axis_features(self, coords: np.ndarray, axis: np.ndarray) -> np.ndarray:
        return np.exp(-self.gamma * (coords[:, None] - axis[None, :]) ** 2)

    def _features(self, points: np.ndarray, hinges: np.ndarray) -> np.ndarray:
        sq = np.sum(points**2, axis=1)[:, None] + np.sum(hinges**2, axis=1)[None, :] - 2.0 * points @ hinges.T
        return np.exp(-self.gamma * np.maximum(sq, 0.0))


def lattice_axes(hinges: np.ndarray) -> list[np.ndarray] | None:
    """The per-axis coordinates when ``hinges`` are every combination of them exactly once, else None."""
    axes = [np.unique(hinges[:, k]) for k in range(hinges.shape[1])]
    if int(np.prod([len(a) for a in axes])) != hinges.shape[0]:
        return None
    if len(np.unique(hinges, axis=0)) != hinges.shape[0]:
        return None
    return axes


def _lattice_product(matrices: list[np.ndarray], index: tuple[np.ndarray, ...], values: np.ndarray) -> np.ndarray:
    """(B_1 x ... x B_D) v for v = ``values`` (n,) or (n, c) put on the lattice at ``index`` (summed where
    indices repeat), then along each axis k in turn multiplied by B_k (g'_..i.. = sum_j B_k[i, j] g_..j..)."""
    grid = np.zeros(tuple(len(m) for m in matrices) + values.shape[1:])
    np.add.at(grid, index, values)
    for k, matrix in enumerate(matrices):
        grid = np.moveaxis(np.tensordot(matrix, grid, axes=([1], [k])), 0, k)
    return grid


def _lattice_to_hinges(grid: np.ndarray, axes: list[np.ndarray], hinges: np.ndarray) -> np.ndarray:
    """Values on the lattice (indexed by per-axis coordinate) read off in the hinges' own order."""
    index = tuple(np.searchsorted(axis, hinges[:, k]) for k, axis in enumerate(axes))
    return grid[index]


def partition_of_unity(points: np.ndarray, low: np.ndarray, high: np.ndarray, halo: float) -> np.ndarray:
    """Unnormalised weight f(x) = prod_k sin^2(pi s_k^- / 2) sin^2(pi s_k^+ / 2) of each point for the
    tile [low, high): s_k^- = (x_k - low_k + halo) / (2 halo) and s_k^+ = (high_k + halo - x_k) / (2 halo),
    clipped to [0, 1], so f is 1 from a halo inside the tile on, 1/2 on its edges (where no other edge is
    within 2 halos) and 0 at the window's edge (with no halo: 1 in the tile). Points are first clipped into
    the tile's window."""
    if halo == 0:
        return np.ones(len(points))
    x = np.clip(points, low - halo, high + halo)
    weight = np.ones(len(points))
    for s in ((x - low + halo) / (2 * halo), (high + halo - x) / (2 * halo)):
        weight *= np.prod(np.sin(0.5 * np.pi * np.clip(s, 0.0, 1.0)) ** 2, axis=1)
    return weight


@dataclass(frozen=True, eq=False)
class _Window:
    members: np.ndarray  # indices into the data points, the tile's own last
    n_owned: int
    rows: slice  # the window's rows in the stacked member list (LocalPosterior._stacked)
    block: slice  # its n x n block in the flat kernel and factor buffers


@dataclass(frozen=True, eq=False)
class LocalIterate:
    """One E-step at the data points: latent mean and variance, and the parts of the bound."""

    latent_mean: np.ndarray  # (u,) E a_X (exact to the conjugate-gradient tolerance)
    latent_variance: np.ndarray  # (u,) Var a_X (windowed RBF part, exact bias part)
    log_det: float  # log det M: the RBF part summed over the tiles given their halos, the bias part exact
    cg_iterations: int  # conjugate-gradient iterations of the two solves together


class LocalPosterior:
    """The posterior over data points X with pseudo-observations (w, t), moments as in the module docstring.

    The solves and the windows work on A = K_g + W^-1 = W^-1/2 M_g W^-1/2 rather than on M_g: H = A^-1, so
    x = A^-1 (t / w) and h = A^-1 1 directly, and a window's A_w = K_w + W_w^-1 is its kernel block with
    1 / w added on the diagonal (no rescaling). Its Cholesky factor L_w gives M_w's as W_w^1/2 L_w, so the
    conjugate gradients on A preconditioned by P run the very iterates of those on M_g preconditioned by
    W^-1/2 P W^-1/2 (x = W^-1/2 z), stopped by the same residual, ||W^1/2 r_A|| = ||r_M||. The kernel
    blocks K_w are computed once and kept in one flat buffer; each factorisation copies them into a second
    one and factors there in place.

    Args:
        kernel: the prior kernel's RBF part.  points: (u, D) distinct data points.  targets: (u,) t.
        settings: tiles, halo and the conjugate-gradient tolerance.  bounds: (lo, hi) of the tiling.
    """

    def __init__(self, kernel: PriorKernel, points: np.ndarray, targets: np.ndarray, settings: LocalSettings,
                 bounds: tuple[np.ndarray, np.ndarray]) -> None:
        self.kernel, self.points, self.targets, self.settings = kernel, points, targets, settings
        self.lo, hi = bounds
        self.shape = np.maximum(np.ceil((hi - self.lo) / settings.tile_m - 1e-9).astype(int), 1)
        self.index = kernel.lattice_index(points)
        self._dense_kernel = kernel(points, points) if self.index is None else None
        tiles = self.tile_of(points)
        self.windows: list[_Window] = []
        members_of: list[np.ndarray] = []
        unity: list[np.ndarray] = []
        rows = entries = 0
        for key in np.unique(tiles, axis=0):
            owned = np.flatnonzero(np.all(tiles == key, axis=1))
            low, high = self.lo + key * settings.tile_m, self.lo + (key + 1) * settings.tile_m
            inside = np.all((points >= low - settings.halo_m) & (points < high + settings.halo_m), axis=1)
            inside[owned] = False
            members = np.concatenate([np.flatnonzero(inside), owned])
            n = len(members)
            self.windows.append(_Window(members, len(owned), slice(rows, rows + n), slice(entries, entries + n * n)))
            members_of.append(members)
            # Owned points outside the tile (beyond the bounds) count as on its edge.
            unity.append(partition_of_unity(np.concatenate([points[members[:n - len(owned)]],
                                                            np.clip(points[owned], low, high)]),
                                            low, high, settings.halo_m))
            rows, entries = rows + n, entries + n * n
        self._stacked = np.concatenate(members_of)
        weight = np.concatenate(unity)
        self._unity = np.sqrt(weight / np.bincount(self._stacked, weights=weight, minlength=len(points))[self._stacked])
        self._kernels = np.empty(entries)
        for window in self.windows:
            self._kernels[window.block] = self._kernel_block(window.members, points[window.members]).ravel()
        self._buffer = np.empty(entries)  # symmetric blocks: the same in C and Fortran order
        self._factors = [self._buffer[w.block].reshape((len(w.members), len(w.members)), order="F")
                         for w in self.windows]
        self._factored: np.ndarray | None = None  # (stacked) the weights each window's factor is of
        self._rbf_variance = np.zeros(len(points))
        self._log_det_terms = np.zeros(len(points))
        self._window_tiles = {tuple(tiles[w.members[-1]]): i for i, w in enumerate(self.windows)}
        self.weights = np.zeros(len(points))
        self.alpha_rbf = self.alpha_one = np.zeros(len(points))
        self.bias_mean = self.bias_variance = 0.0

    @property
    def factors(self) -> tuple[np.ndarray, ...]:
        """The windows' current Cholesky factors L_w (lower triangles), in window order."""
        return tuple(self._factors)

    def partition_sums(self) -> np.ndarray:
        """sum_w D_w^2 at each data point over the windows holding it (1 by construction: the preconditioner's
        weights are a partition of unity)."""
        return np.bincount(self._stacked, weights=self._unity**2, minlength=len(self.points))

    def tile_of(self, points: np.ndarray) -> np.ndarray:
        """(n, D) integer tile of each point (points outside the bounds go to the nearest tile)."""
        key = np.floor((points - self.lo) / self.settings.tile_m).astype(int)
        return np.clip(key, 0, self.shape - 1)

    def e_step(self, weights: np.ndarray, solved: tuple[np.ndarray, np.ndarray] | None = None,
               tolerance: float | None = None, reuse_within: float = 0.0) -> LocalIterate:
        """Latent moments at the data points under pseudo-observation precisions ``weights`` (all > 0).

        With A = K_g + W^-1 (RBF part only; H = A^-1), two conjugate-gradient solves (preconditioned by the
        windows' factors, additive Schwarz), warm-started from the previous E-step's solution, give
        x = A^-1 (t / w) and h = A^-1 1; the bias weight then enters exactly (Sherman-Morrison on sigma 1 1^T):

            v_b = 1 / (1 / sigma + 1^T h),   b = v_b 1^T x,   rho(q) = 1 - k_g(q, X) h,
            E a(q) = k_g(q, X) x + rho(q) b,   Var a(q) = Var_g a(q) + rho(q)^2 v_b,

        and only Var_g a(q) is windowed (:meth:`_factor`). A window is refactored only when one of its
        weights differs from those it was factored at by more than the fraction ``reuse_within`` (0: unless
        identical), so the windows away from an update's points are factored once per update. Kept factors
        at w' with |w - w'| <= eps w' still precondition exactly (the solves use A at w), and
        their windowed variances and log-determinant are those at w' (relative change at most about 2 eps:
        d diag(M_w^-1) = -M_w^-1 dM_w M_w^-1 and ||M_w^-1 (M_w - I)|| <= 1). ``tolerance`` is the solves'
        relative residual (default ``cg_tol``; the EM loosens it while xi still moves by much more, see
        ``SBHM._local_em``). ``solved`` = (x, h) restores a saved E-step without the solves (bit-identical
        moments after a load).
        """
        self._factor(weights, reuse_within)
        self.weights = weights
        iterations = 0
        if solved is None:
            rhs = np.stack([self.targets / weights, np.ones_like(weights)], axis=1)
            z, iterations = self.solve(rhs, np.stack([self.alpha_rbf, self.alpha_one], axis=1),
                                        self.settings.cg_tol if tolerance is None else tolerance)
            solved = z[:, 0].copy(), z[:, 1].copy()
        self.alpha_rbf, self.alpha_one = solved
        total = float(np.sum(self.alpha_one))
        self.bias_variance = 1.0 / (1.0 / self.kernel.sigma + total)
        self.bias_mean = self.bias_variance * float(np.sum(self.alpha_rbf))
        products = self._kernel_times(self.points, np.stack([self.alpha_one, self.alpha_rbf], axis=1))
        rho = 1.0 - products[:, 0]
        mean = products[:, 1] + rho * self.bias_mean
        variance = self._rbf_variance + rho**2 * self.bias_variance
        log_det = float(np.sum(self._log_det_terms)) + float(np.log1p(self.kernel.sigma * total))
        return LocalIterate(mean, variance, log_det, iterations)

    def _factor(self, weights: np.ndarray, reuse_within: float) -> None:
        """Cholesky factors L_w of the windows' A_w = K_w + W_w^-1 whose weights moved by more than the
        fraction ``reuse_within`` (all on the first call), and from them the windowed RBF variances and
        log-determinant terms of their owned points.

        With the owned block o last, (A_w^-1)_oo = (L_oo L_oo^T)^-1, so its diagonal needs only the corner
        L_oo of the factor; since K_g - K_g A^-1 K_g = W^-1 - W^-1 A^-1 W^-1 at the data points,

            Var_g a_j = (1 - (A_w^-1)_jj / w_j) / w_j,   log det M (RBF part) = sum_tiles sum_o (log w_o + 2 log (L_oo)_oo).
        """
        current = weights[self._stacked]
        if self._factored is None:
            self._factored = current
            stale = np.ones(len(self.windows), dtype=bool)
        else:
            change = np.abs(current - self._factored) / self._factored
            stale = np.maximum.reduceat(change, [w.rows.start for w in self.windows]) > reuse_within
        for i in np.flatnonzero(stale):
            window = self.windows[i]
            n = len(window.members)
            self._factored[window.rows] = current[window.rows]
            block = self._buffer[window.block]
            np.copyto(block, self._kernels[window.block])
            block[:: n + 1] += 1.0 / current[window.rows]
            # Fortran order, factored in place; only the lower triangle is read from here on.
            chol, info = lapack.dpotrf(self._factors[i], lower=1, clean=0, overwrite_a=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"dpotrf failed (info {info})")
            self._factors[i] = chol
            owned, owned_weights = window.members[-window.n_owned:], current[window.rows][-window.n_owned:]
            corner = chol[-window.n_owned:, -window.n_owned:]
            # (L_oo L_oo^T)^-1 = (A_w^-1)_oo: its diagonal (dpotri reads and writes the lower triangle).
            self._log_det_terms[owned] = np.log(owned_weights) + 2.0 * np.log(np.diag(corner))
            inverse, info = lapack.dpotri(corner, lower=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"dpotri failed (info {info})")
            self._rbf_variance[owned] = np.maximum((1.0 - np.diag(inverse) / owned_weights) / owned_weights, 0.0)

    def alpha(self) -> np.ndarray:
        """(u,) dual coefficients of the full kernel: E a(q) = (sigma + k_g(q, X)) alpha."""
        return self.alpha_rbf - self.bias_mean * self.alpha_one

    def moments(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latent mean (exact) and variance (RBF part k_g(q, q) - ||L_w^-1 k_g(X_w, q)||^2 from the window
        of the tile each query lies in)."""
        products = self._kernel_times(queries, np.stack([self.alpha_one, self.alpha_rbf], axis=1))
        rho = 1.0 - products[:, 0]
        mean = products[:, 1] + rho * self.bias_mean
        variance = self.kernel.diagonal(queries)
        tiles = self.tile_of(queries)
        for key in np.unique(tiles, axis=0):
            rows = np.flatnonzero(np.all(tiles == key, axis=1))
            index = self._window_of(key)
            window = self.windows[index]
            cross = self._kernel_block(window.members, queries[rows])
            projected = solve_triangular(self._factors[index], cross, lower=True, check_finite=False)
            variance[rows] -= np.einsum("ij,ij->j", projected, projected)
        return mean, np.maximum(variance, 0.0) + rho**2 * self.bias_variance

    def covariance_with(self, queries: np.ndarray, point: np.ndarray) -> np.ndarray:
        """Cov(a(q), a(point)) for every query, exact to the solver's tolerance (nEI's joint quantity):
        k_g(q, p) - k_g(q, X) A^-1 k_g(X, p) + rho(q) rho(p) v_b, A^-1 k_g(X, p) by one more conjugate-gradient
        solve."""
        k_point = self.kernel(self.points, point[None, :])
        solved, _ = self.solve(k_point, np.zeros_like(k_point), self.settings.cg_tol)
        products = self._kernel_times(queries, np.stack([solved[:, 0], self.alpha_one], axis=1))
        rbf = self.kernel(queries, point[None, :])[:, 0] - products[:, 0]
        rho = 1.0 - products[:, 1]
        rho_point = 1.0 - float(self._kernel_times(point[None, :], self.alpha_one[:, None])[0, 0])
        return rbf + rho * rho_point * self.bias_variance

    def _kernel_block(self, members: np.ndarray, queries: np.ndarray) -> np.ndarray:
        """k_g(X_members, queries): from the per-axis lattice kernels when both lie on the lattice."""
        query_index = None if self.index is None else self.kernel.lattice_index(queries)
        if self.index is not None and query_index is not None:
            return self.kernel.lattice_block(tuple(i[members] for i in self.index), query_index)
        return self.kernel(self.points[members], queries)

    def _kernel_times(self, queries: np.ndarray, values: np.ndarray) -> np.ndarray:
        """k_g(queries, X) values for each column of values (u, c): over the lattice when X and the queries
        are hinges, else a dense block."""
        query_index = None if self.index is None else self.kernel.lattice_index(queries)
        if self.index is not None and query_index is not None:
            return self.kernel.lattice_matvec(self.index, values)[query_index]
        return self.kernel(queries, self.points) @ values

    def _matvec(self, v: np.ndarray) -> np.ndarray:
        """A v = K_g v + W^-1 v for each column of v (u, c)."""
        if self._dense_kernel is not None:
            return self._dense_kernel @ v + v / self.weights[:, None]
        assert self.index is not None
        return self.kernel.lattice_matvec(self.index, v)[self.index] + v / self.weights[:, None]

    def precondition(self, r: np.ndarray) -> np.ndarray:
        """P r = sum_w E_w D_w A_w^-1 D_w E_w^T r for each column of r (u, c): every window's rows gathered
        and weighted at once, solved by its factor, and the sums scattered back at once."""
        stacked = r[self._stacked] * self._unity[:, None]
        for window, chol in zip(self.windows, self._factors):
            stacked[window.rows] = lapack.dpotrs(chol, stacked[window.rows], lower=1)[0]
        stacked *= self._unity[:, None]
        return np.stack([np.bincount(self._stacked, weights=column, minlength=r.shape[0]) for column in stacked.T],
                        axis=1)

    def solve(self, rhs: np.ndarray, start: np.ndarray, tolerance: float) -> tuple[np.ndarray, int]:
        """A^-1 rhs for each column of rhs (u, c), by preconditioned conjugate gradients (one per column,
        run together) from ``start`` until ||W^1/2 r|| <= tolerance ||W^1/2 rhs|| (M_g's relative residual);
        returns (solution, iterations). A start that already meets the tolerance costs one product."""
        root = np.sqrt(self.weights)[:, None]
        x = start.copy()
        r = rhs - self._matvec(x)
        target = tolerance * np.linalg.norm(root * rhs, axis=0)
        p = np.zeros_like(r)
        rz = np.ones(r.shape[1])
        for iteration in range(self.settings.cg_max_iterations + 1):
            if np.all(np.linalg.norm(root * r, axis=0) <= target):
                return x, iteration
            z = self.precondition(r)
            rz, rz_old = np.sum(r * z, axis=0), rz
            p = z + np.divide(rz, rz_old, out=np.zeros_like(rz), where=rz_old > 0) * p  # p = z at the start
            q = self._matvec(p)
            curvature = np.sum(p * q, axis=0)
            step = np.divide(rz, curvature, out=np.zeros_like(rz), where=curvature > 0)  # 0: a solved column
            x += step * p
            r -= step * q
        raise np.linalg.LinAlgError(f"conjugate gradients did not reach {tolerance:g} in "
                                    f"{self.settings.cg_max_iterations} iterations")

    def _window_of(self, key: np.ndarray) -> int:
        """The window of tile ``key``, or of the nearest tile that holds data."""
        index = self._window_tiles.get(tuple(int(k) for k in key))
        if index is not None:
            return index
        tiles = np.array(list(self._window_tiles.keys()))
        return list(self._window_tiles.values())[int(np.argmin(np.sum((tiles - key) ** 2, axis=1)))]
