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

x and h come from conjugate gradients on M_g (eigenvalues >= 1), so the means, the bias terms and the
cross-covariance nEI needs are exact to the solver's tolerance; K_g v costs O(G^(D+1)) on the hinge
lattice (per-axis kernels, no u x u matrix). Only the bracket, the RBF part of the variance, is
approximated: the bounding box of the hinges is cut into square tiles of side ``tile_m`` and each tile's
bracket is computed from the pseudo-observations within ``halo_m`` of the tile (its window), ignoring
farther data. The windows' Cholesky factors also precondition the conjugate gradients (additive
Schwarz). Cost per EM iteration: the tiles times one window factorisation plus the CG iterations times
the windows' triangular solves and one lattice product: linear in the number of points at a fixed tile
and halo.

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
        self._axis_kernels = None if self.axes is None else [
            self._axis_features(axis, axis) @ self._axis_features(axis, axis).T for axis in self.axes]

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
        """k_g(L, X) values over the whole lattice L, X the lattice points ``index``: values put on the
        lattice and multiplied by the per-axis kernels sum_h exp(-gamma (l_k - h_k)^2) exp(-gamma (x_k - h_k)^2)
        (O(G^(D+1)), no u x u matrix)."""
        assert self._axis_kernels is not None
        grid = np.zeros(tuple(len(axis) for axis in self._axis_kernels))
        np.add.at(grid, index, values)
        for k, kernel in enumerate(self._axis_kernels):
            grid = np.moveaxis(np.tensordot(kernel, grid, axes=([1], [k])), 0, k)
        return self.sigma * grid

    def weight_mean(self, points: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """sigma [1, Phi_rbf]^T alpha over the hinges: the weight-space mean behind dual coefficients alpha."""
        if self.axes is not None:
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


def _lattice_to_hinges(grid: np.ndarray, axes: list[np.ndarray], hinges: np.ndarray) -> np.ndarray:
    """Values on the lattice (indexed by per-axis coordinate) read off in the hinges' own order."""
    index = tuple(np.searchsorted(axis, hinges[:, k]) for k, axis in enumerate(axes))
    return grid[index]


@dataclass(frozen=True, eq=False)
class _Window:
    members: np.ndarray  # indices into the data points, the tile's own last
    n_owned: int
    kernel: np.ndarray  # k_g(members, members)


@dataclass(frozen=True, eq=False)
class LocalIterate:
    """One E-step at the data points: latent mean and variance, and the parts of the bound."""

    latent_mean: np.ndarray  # (u,) E a_X (exact to the conjugate-gradient tolerance)
    latent_variance: np.ndarray  # (u,) Var a_X (windowed RBF part, exact bias part)
    log_det: float  # log det M: the RBF part summed over the tiles given their halos, the bias part exact
    cg_iterations: int  # conjugate-gradient iterations of the two solves together


class LocalPosterior:
    """The posterior over data points X with pseudo-observations (w, t), moments as in the module docstring.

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
        for key in np.unique(tiles, axis=0):
            owned = np.flatnonzero(np.all(tiles == key, axis=1))
            start = self.lo + key * settings.tile_m - settings.halo_m
            stop = self.lo + (key + 1) * settings.tile_m + settings.halo_m
            inside = np.all((points >= start) & (points < stop), axis=1)
            inside[owned] = False
            members = np.concatenate([np.flatnonzero(inside), owned])
            self.windows.append(_Window(members, len(owned), kernel(points[members], points[members])))
        self._window_tiles = {tuple(tiles[w.members[-1]]): i for i, w in enumerate(self.windows)}
        self._factors: list[np.ndarray] = []
        self.weights = np.zeros(len(points))
        self.alpha_rbf = self.alpha_one = np.zeros(len(points))
        self.bias_mean = self.bias_variance = 0.0

    def tile_of(self, points: np.ndarray) -> np.ndarray:
        """(n, D) integer tile of each point (points outside the bounds go to the nearest tile)."""
        key = np.floor((points - self.lo) / self.settings.tile_m).astype(int)
        return np.clip(key, 0, self.shape - 1)

    def e_step(self, weights: np.ndarray, solved: tuple[np.ndarray, np.ndarray] | None = None) -> LocalIterate:
        """Latent moments at the data points under pseudo-observation precisions ``weights`` (all > 0).

        With M_g = I + W^1/2 K_g W^1/2 (RBF part only) and H = W^1/2 M_g^-1 W^1/2 = (K_g + W^-1)^-1, two
        conjugate-gradient solves (preconditioned by the windows' factors, additive Schwarz) give
        x = H (t / w) and h = H 1; the bias weight then enters exactly (Sherman-Morrison on sigma 1 1^T):

            v_b = 1 / (1 / sigma + 1^T h),   b = v_b 1^T x,   rho(q) = 1 - k_g(q, X) h,
            E a(q) = k_g(q, X) x + rho(q) b,   Var a(q) = Var_g a(q) + rho(q)^2 v_b,

        and only Var_g a(q) = k_g(q, q) - ||L_w^-1 W^1/2 k_g(X_w, q)||^2 is windowed (the tile's window w).
        ``solved`` = (x, h) restores a saved E-step without the solves (bit-identical moments after a load).
        """
        self.weights = weights
        root = np.sqrt(weights)
        self._factors = []
        variance = np.empty(len(weights))
        log_det = 0.0
        for window in self.windows:
            r = root[window.members]
            matrix = r[:, None] * window.kernel * r[None, :]
            matrix[np.diag_indices(len(r))] += 1.0
            # M_w is symmetric, so its transpose is the same matrix already in Fortran order (no copy).
            chol, info = lapack.dpotrf(matrix.T, lower=1, clean=1, overwrite_a=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"dpotrf failed (info {info})")
            self._factors.append(chol)
            owned = window.members[-window.n_owned:]
            corner = chol[-window.n_owned:, -window.n_owned:]
            inverse, info = lapack.dtrtri(corner, lower=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"dtrtri failed (info {info})")
            # The owned block is last, so its entries of diag M_w^-1 need only the corner of L_w^-1.
            variance[owned] = np.maximum((1.0 - np.einsum("ij,ij->j", inverse, inverse)) / weights[owned], 0.0)
            log_det += 2.0 * float(np.sum(np.log(np.diag(corner))))
        iterations = 0
        if solved is None:
            # Warm start from the previous E-step's solution (the EM changes W a little each iteration).
            start = np.stack([self.alpha_rbf, self.alpha_one], axis=1) / root[:, None]
            z, iterations = self._solve(np.stack([self.targets / root, root], axis=1), root, start)
            solved = root * z[:, 0], root * z[:, 1]
        self.alpha_rbf, self.alpha_one = solved
        total = float(np.sum(self.alpha_one))
        self.bias_variance = 1.0 / (1.0 / self.kernel.sigma + total)
        self.bias_mean = self.bias_variance * float(np.sum(self.alpha_rbf))
        rho = 1.0 - self._kernel_times(self.points, self.alpha_one)
        mean = self._kernel_times(self.points, self.alpha_rbf) + rho * self.bias_mean
        variance += rho**2 * self.bias_variance
        log_det += float(np.log1p(self.kernel.sigma * total))
        return LocalIterate(mean, variance, log_det, iterations)

    def alpha(self) -> np.ndarray:
        """(u,) dual coefficients of the full kernel: E a(q) = (sigma + k_g(q, X)) alpha."""
        return self.alpha_rbf - self.bias_mean * self.alpha_one

    def moments(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latent mean (exact) and variance (RBF part from the window of the tile each query lies in)."""
        rho = 1.0 - self._kernel_times(queries, self.alpha_one)
        mean = self._kernel_times(queries, self.alpha_rbf) + rho * self.bias_mean
        variance = self.kernel.diagonal(queries)
        tiles = self.tile_of(queries)
        for key in np.unique(tiles, axis=0):
            rows = np.flatnonzero(np.all(tiles == key, axis=1))
            index = self._window_of(key)
            window = self.windows[index]
            cross = self.kernel(self.points[window.members], queries[rows])
            projected = solve_triangular(self._factors[index], np.sqrt(self.weights[window.members])[:, None] * cross,
                                         lower=True, check_finite=False)
            variance[rows] -= np.einsum("ij,ij->j", projected, projected)
        return mean, np.maximum(variance, 0.0) + rho**2 * self.bias_variance

    def covariance_with(self, queries: np.ndarray, point: np.ndarray) -> np.ndarray:
        """Cov(a(q), a(point)) for every query, exact to the solver's tolerance (nEI's joint quantity):
        k_g(q, p) - k_g(q, X) H k_g(X, p) + rho(q) rho(p) v_b, H k_g(X, p) by one more conjugate-gradient solve."""
        root = np.sqrt(self.weights)
        k_point = self.kernel(self.points, point[None, :])
        solved, _ = self._solve(root[:, None] * k_point, root, np.zeros_like(k_point))
        rbf = self.kernel(queries, point[None, :])[:, 0] - self._kernel_times(queries, root * solved[:, 0])
        rho = 1.0 - self._kernel_times(queries, self.alpha_one)
        rho_point = 1.0 - float(self._kernel_times(point[None, :], self.alpha_one)[0])
        return rbf + rho * rho_point * self.bias_variance

    def _kernel_times(self, queries: np.ndarray, values: np.ndarray) -> np.ndarray:
        """k_g(queries, X) values: over the lattice when X and the queries are hinges, else a dense block."""
        query_index = None if self.index is None else self.kernel.lattice_index(queries)
        if self.index is not None and query_index is not None:
            return self.kernel.lattice_matvec(self.index, values)[query_index]
        return self.kernel(queries, self.points) @ values

    def _matvec(self, root: np.ndarray, v: np.ndarray) -> np.ndarray:
        """M_g v = v + W^1/2 K_g W^1/2 v for each column of v (u, c)."""
        scaled = root[:, None] * v
        if self._dense_kernel is not None:
            return v + root[:, None] * (self._dense_kernel @ scaled)
        assert self.index is not None
        product = np.stack([self.kernel.lattice_matvec(self.index, column)[self.index] for column in scaled.T], axis=1)
        return v + root[:, None] * product

    def _precondition(self, r: np.ndarray) -> np.ndarray:
        """Additive Schwarz: the sum over windows of M_w^-1 applied to the window's rows of r (u, c)."""
        z = np.zeros_like(r)
        for window, chol in zip(self.windows, self._factors):
            z[window.members] += lapack.dpotrs(chol, r[window.members], lower=1)[0]
        return z

    def _solve(self, rhs: np.ndarray, root: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, int]:
        """M_g^-1 rhs for each column of rhs (u, c), by preconditioned conjugate gradients (one per column,
        run together) from ``start`` to ``cg_tol`` relative residual; returns (solution, iterations)."""
        x = start.copy()
        r = rhs - self._matvec(root, x)
        z = self._precondition(r)
        p = z.copy()
        rz = np.sum(r * z, axis=0)
        target = self.settings.cg_tol * np.linalg.norm(rhs, axis=0)
        for iteration in range(self.settings.cg_max_iterations + 1):
            if np.all(np.linalg.norm(r, axis=0) <= target):
                return x, iteration
            q = self._matvec(root, p)
            curvature = np.sum(p * q, axis=0)
            step = np.divide(rz, curvature, out=np.zeros_like(rz), where=curvature > 0)  # 0: a solved column
            x += step * p
            r -= step * q
            z = self._precondition(r)
            rz, rz_old = np.sum(r * z, axis=0), rz
            p = z + np.divide(rz, rz_old, out=np.zeros_like(rz), where=rz_old > 0) * p
        raise np.linalg.LinAlgError(f"conjugate gradients did not reach {self.settings.cg_tol:g} in "
                                    f"{self.settings.cg_max_iterations} iterations")

    def _window_of(self, key: np.ndarray) -> int:
        """The window of tile ``key``, or of the nearest tile that holds data."""
        index = self._window_tiles.get(tuple(int(k) for k in key))
        if index is not None:
            return index
        tiles = np.array(list(self._window_tiles.keys()))
        return list(self._window_tiles.values())[int(np.argmin(np.sum((tiles - key) ** 2, axis=1)))]
