"""The SBHM on a hinge lattice finer than its RBF, in the lattice's per-axis eigenbasis (issue 25).

With hinges on a lattice x_h = (a_i, b_j) the features factor per axis,

    phi_h(q) = exp(-gamma (q_x - a_i)^2) exp(-gamma (q_y - b_j)^2) = f_x(q_x)_i f_y(q_y)_j,

so the RBF part of the latent a(q) = w_0 + sum_h w_h phi_h(q) is f_x(q_x)^T W f_y(q_y) with the weights W
(n_x, n_y) on the lattice, W_ij ~ N(0, sigma) independent. On an axis k with lattice coordinates c the
kernel matrix F_k = exp(-gamma (c_i - c_j)^2) = Q_k diag(e_k) Q_k^T is symmetric positive semi-definite;
when the lattice spacing is well below the RBF width 1/sqrt(gamma) its eigenvalues fall off like a Gaussian's
spectrum (on a 2.5 mm axis of 69 points at gamma = 1e4 m^-2: 39 of 69 above 1e-10 of the largest, squared).
The orthogonal change of weights V = Q_x^T W Q_y keeps V_ab ~ N(0, sigma) independent, and

    a(q) = w_0 + sum_ab V_ab psi_x(q_x)_a psi_y(q_y)_b,   psi_k(c) = f_k(c)^T Q_k,

exactly. On the lattice itself psi_k(c_i) = (Q_k diag(e_k))_i, so the mode (a, b) adds the prior kernel
sigma e_x,a^2 e_y,b^2 (Q_x)_ia (Q_y)_jb (Q_x)_i'a (Q_y)_j'b to a: the variance sigma e_x,a^2 e_y,b^2 summed
over the lattice's nodes (Q's columns have unit norm). This module keeps the modes whose summed variance
exceeds ``tol`` (``SpectralSettings``, latent units squared; a "hyperbolic cross", about 25 % fewer modes
than the same cut per axis) and drops the rest: a Gaussian model with d' weights whose prior kernel on the
lattice differs from the full one by the dropped modes, whose trace is ``SpectralBasis.dropped_variance``.
The cut is absolute because the data pull on every mode alike: under the paper's sigma = 1e4 a mode 1e-7
below the largest still adds a variance of about 0.05 (a cut relative to the largest mode moved p by up to
3.7e-2, measured), so a wider prior keeps more modes. On the 2.5 mm BOX grid (69 x 69, gamma = 1e4 m^-2)
the default keeps d' = 824 of 4,762 weights under sigma = 1 (the converged preset) and 1,316 under
sigma = 1e4; the moments then differ from the exact solver's by about 2e-5 in p (``benchmarks/bench_sbhm.py``,
the tests).

Everything else is the SBHM's own algebra in d' dimensions over the pseudo-observations (w_j, t_j) on the
lattice (``sbhm_local``'s module docstring): P = I / sigma + Psi^T diag(w) Psi, P m = Psi^T t. Data on
the lattice make Psi a Kronecker product restricted to data points, and the products never form Psi:

    P_RBF[(a,b),(c,d)] = sum_i psi_x[i,a] psi_x[i,c] G_i[b,d],   G_i = psi_y^T diag(w_i.) psi_y,
    P v = v / sigma + Psi^T (w * Psi v),   Psi v and Psi^T v by two small products per axis,
    Var a(i, j) = psi(i, j)^T S psi(i, j), from L^-1 by per-node Gram matrices (:meth:`SpectralPosterior.lattice_moments`).

**The dense block and the light modes.** The paper's sigma = 1e4 keeps many modes (1,316 on the 2.5 mm BOX),
and a factorisation of all of them per EM iteration is the update's whole cost. Their prior variances span
decades, and a mode near the cut is weakly informed: its data precision sum w psi^2 is a small multiple of
its prior precision 1 / sigma. So the kept modes are split at ``SpectralSettings.covariance_tol``:

- the dense block D (the bias and the modes above the cut) has its exact joint precision P_DD, factored;
- the light modes F (the rest of the kept modes) keep only the diagonal of P_FF;
- the posterior mean m is exact over every kept mode: P m = Psi^T t solved by conjugate gradients,
  preconditioned by the block-diagonal M = diag(P_DD, diag P_FF), from M^-1 Psi^T t (scipy's ``cg``, about 6 iterations);
- the covariance is M^-1: exact within D, the light modes uncorrelated with variance 1 / P_ll. So every
  variance, cross-covariance and draw is that of N(m, M^-1), and log det P in the bound is log det M.

Dropping the light modes outright moves p by 1e-3 on the BOX grid (their pull on the mean is first order
in their variance); keeping their mean exact and only their correlations approximate leaves about 1e-4
(``benchmarks/bench_sbhm.py``, the tests). ``covariance_tol=None`` makes every kept mode dense: the exact
posterior of the truncated model. An E-step costs one d_D x d_D Cholesky and triangular inverse
((2/3) d_D^3) plus lattice products O(d_D r (r + n)) and the conjugate gradients' O(r n^2) each:
independent of how many points were observed, where the exact data-space form costs (2/3) u^3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack, solve_triangular
from scipy.sparse.linalg import LinearOperator, cg

from bro_console.core.sbhm_local import lattice_axes

VARIANCE_ROWS = 64
"""Rows of L^-1 per block in :meth:`SpectralPosterior.lattice_moments` (bounds its buffers to a few MB)."""
MEAN_CG_TOL = 1e-12
"""Relative residual at which the mean's conjugate gradients stop (:meth:`SpectralPosterior._solve_mean`): the
lattice mean then agrees with one dense block's direct solve to about 1e-9 on the 2.5 mm BOX."""
MEAN_CG_MAX_ITERATIONS = 500
"""Past this the mean's conjugate gradients fail (LinAlgError; the update then changes nothing): 5-11 are usual."""


@dataclass(frozen=True)
class SpectralSettings:
    """Attributes:
        tol: the 2D modes (a, b) with sigma e_x,a^2 e_y,b^2 > tol are kept (e the eigenvalues of the axes'
            kernel matrices, sigma the prior variance): the prior variance a mode adds to the latent, summed
            over the lattice's nodes (latent units squared).
        covariance_tol: the kept modes with a variance above max(tol, covariance_tol) form the dense block,
            whose joint posterior covariance is exact; the others, the light modes, enter the posterior mean
            exactly (conjugate gradients over every kept mode) and the covariance through the diagonal of their
            precision alone (the module docstring). None: every kept mode is dense, the exact posterior of the
            truncated model.
    """

    tol: float = 2.5e-4
    covariance_tol: float | None = 1.6e-2

    def __post_init__(self) -> None:
        if not (0 < self.tol < 1):
            raise ValueError(f"SpectralSettings: need 0 < tol < 1, got {self.tol}")
        if self.covariance_tol is not None and not (0 < self.covariance_tol < 1):
            raise ValueError(f"SpectralSettings: need covariance_tol None or in (0, 1), got {self.covariance_tol}")


class SpectralBasis:
    """The per-axis eigenbases of a 2D hinge lattice (any further axes hold one coordinate each).

    Args:
        hinges: (M, D) hinge points forming a lattice with exactly two axes of more than one coordinate.
        gamma: RBF width, m^-2.  sigma: the weights' prior variance.  settings: the truncation.

    Raises:
        ValueError: when the hinges are not such a lattice.
    """

    def __init__(self, hinges: np.ndarray, gamma: float, sigma: float, settings: SpectralSettings) -> None:
        axes = lattice_axes(hinges)
        if axes is None:
            raise ValueError("spectral SBHM: the hinge points do not form a lattice")
        self.wide = [k for k, axis in enumerate(axes) if len(axis) > 1]
        if len(self.wide) != 2:
            raise ValueError(f"spectral SBHM: needs a lattice with two axes of several points, got sizes "
                             f"{[len(a) for a in axes]}")
        self.axes, self.gamma, self.sigma, self.settings = axes, float(gamma), float(sigma), settings
        self.eigenvectors: list[np.ndarray] = []  # Q_k, (n_k, r_k): the modes with a kept partner
        self.on_lattice: list[np.ndarray] = []  # psi_k at the axis' own coordinates, (n_k, r_k)
        spectra = []
        for k in self.wide:
            kernel = np.exp(-self.gamma * (axes[k][:, None] - axes[k][None, :]) ** 2)
            values, vectors = np.linalg.eigh(kernel)
            values, vectors = np.maximum(values[::-1], 0.0), vectors[:, ::-1]
            spectra.append(values**2)
            self.eigenvectors.append(vectors)
            self.on_lattice.append(vectors * values)
        variance = self.sigma * np.outer(*spectra)
        kept = variance > settings.tol
        ranks = (int(np.flatnonzero(kept.any(axis=1))[-1]) + 1, int(np.flatnonzero(kept.any(axis=0))[-1]) + 1)
        self.eigenvectors = [q[:, :r] for q, r in zip(self.eigenvectors, ranks)]
        self.on_lattice = [psi[:, :r] for psi, r in zip(self.on_lattice, ranks)]
        self.kept = kept[: ranks[0], : ranks[1]]
        # Trace of the dropped part of the prior kernel on the lattice, and of the whole.
        self.dropped_variance = float(variance[~kept].sum())
        self.total_variance = float(variance.sum())
        # Rows of the kept weights in a tensor-grid vector [bias, mode (a, b) at 1 + a r_y + b], and the
        # modes' per-axis indices (ordered by a, then b).
        self.selected = np.concatenate([[0], 1 + np.flatnonzero(self.kept.ravel())])
        self.mode_x, self.mode_y = np.nonzero(self.kept)
        # The dense block: the bias and the modes above the covariance cut (a hyperbolic cross inside the kept
        # one), as positions in the reduced vector; the light modes are the rest.
        cut = max(settings.tol, settings.covariance_tol or 0.0)
        dense = variance[self.mode_x, self.mode_y] > cut
        self.dense_positions = np.concatenate([[0], 1 + np.flatnonzero(dense)])
        self.light_positions = 1 + np.flatnonzero(~dense)
        self.dense_x, self.dense_y = self.mode_x[dense], self.mode_y[dense]
        self.light_x, self.light_y = self.mode_x[~dense], self.mode_y[~dense]
        self.dense_offsets = self.dense_x * self.ranks[1] + self.dense_y  # a r_y + b
        # P_RBF[k, l] = sum_i psi_x[i, a_k] psi_x[i, a_l] G_i[b_k, b_l] is symmetric, so it is gathered from
        # the products of the x pairs a >= c alone (row a (a + 1) / 2 + c) with the y pair (b, d) of the same
        # order (column b r + d, r the dense block's y modes).
        self.dense_ranks = (int(self.dense_x.max(initial=0)) + 1, int(self.dense_y.max(initial=0)) + 1)
        self.x_pairs = np.tril_indices(self.dense_ranks[0])
        ordered = self.dense_x[:, None] >= self.dense_x[None, :]
        high, low = np.maximum.outer(self.dense_x, self.dense_x), np.minimum.outer(self.dense_x, self.dense_x)
        first = np.where(ordered, self.dense_y[:, None], self.dense_y[None, :])
        second = np.where(ordered, self.dense_y[None, :], self.dense_y[:, None])
        self._gather = ((high * (high + 1) // 2 + low) * self.dense_ranks[1] ** 2
                        + first * self.dense_ranks[1] + second).ravel()
        for value in vars(self).values():  # read-only: maps with the same lattice share one basis
            for array in value if isinstance(value, (list, tuple)) else [value]:
                if isinstance(array, np.ndarray):
                    array.flags.writeable = False

    @property
    def ranks(self) -> tuple[int, int]:
        """(r_x, r_y), the modes per axis that have a kept partner (the tensor grid)."""
        return self.on_lattice[0].shape[1], self.on_lattice[1].shape[1]

    @property
    def dim(self) -> int:
        """d' = 1 + the kept modes (the bias first)."""
        return len(self.selected)

    @property
    def dense_dim(self) -> int:
        """1 + the dense block's modes (d' when every kept mode is dense)."""
        return len(self.dense_positions)

    @property
    def grid_dim(self) -> int:
        """1 + r_x r_y, the length of a tensor-grid vector."""
        return 1 + self.ranks[0] * self.ranks[1]

    def lattice_index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Per-axis indices (i, j) of ``points`` on the two wide axes when every point is a lattice node
        (exact coordinates), else None."""
        for k, axis in enumerate(self.axes):
            if k not in self.wide and not np.all(points[:, k] == axis[0]):
                return None
        index = []
        for k in self.wide:
            axis = self.axes[k]
            i = np.clip(np.searchsorted(axis, points[:, k]), 0, len(axis) - 1)
            if not np.array_equal(axis[i], points[:, k]):
                return None
            index.append(i)
        return index[0], index[1]

    def features(self, points: np.ndarray) -> np.ndarray:
        """(n, d') reduced features psi(q) = [1, s(q) psi_x(q_x) (x) psi_y(q_y)], s(q) the RBF factors of the
        one-coordinate axes (1 on the lattice's plane)."""
        scale = np.ones(len(points))
        for k, axis in enumerate(self.axes):
            if k not in self.wide:
                scale *= np.exp(-self.gamma * (points[:, k] - axis[0]) ** 2)
        px, py = (np.exp(-self.gamma * (points[:, k][:, None] - self.axes[k][None, :]) ** 2) @ q
                  for k, q in zip(self.wide, self.eigenvectors))
        rbf = (px[:, :, None] * py[:, None, :]).reshape(len(points), -1) * scale[:, None]
        return np.concatenate([np.ones((len(points), 1)), rbf], axis=1)[:, self.selected]

    def rbf_block(self, products: np.ndarray) -> np.ndarray:
        """The dense modes' block of sum_i (psi_x[i] psi_x[i]^T) (x) G_i from ``products`` [(a, c), (b, d)] over
        the x pairs ``x_pairs`` (a >= c) and every y pair of the dense block."""
        n = len(self.dense_x)
        return products.ravel().take(self._gather).reshape(n, n)

    def to_grid(self, reduced: np.ndarray) -> np.ndarray:
        """A reduced vector (d',) as the tensor grid's (r_x r_y + 1,), zero at the dropped modes."""
        full = np.zeros(self.grid_dim)
        full[self.selected] = reduced
        return full


@dataclass(frozen=True, eq=False)
class SpectralIterate:
    """One E-step: latent moments at the data points and the parts of the bound."""

    latent_mean: np.ndarray  # (u,)
    latent_variance: np.ndarray  # (u,)
    log_det_precision: float  # log det P
    rhs_dot_mean: float  # (Psi^T t)^T m = m^T P m


class SpectralPosterior:
    """The reduced posterior over d' weights given pseudo-observations on the lattice: N(m, P^-1) when every kept
    mode is dense, else the block approximation of the module docstring (exact m, approximate covariance).

    Args:
        basis: the lattice's eigenbasis.  sigma: prior variance of every weight.
        index: (i, j) lattice indices of the u distinct data points.  targets: (u,) t.
    """

    def __init__(self, basis: SpectralBasis, sigma: float, index: tuple[np.ndarray, np.ndarray],
                 targets: np.ndarray) -> None:
        self.basis, self.sigma, self.index = basis, float(sigma), index
        self.shape = (basis.on_lattice[0].shape[0], basis.on_lattice[1].shape[0])
        self._rhs = self._project(self._on_grid(targets))
        self.mean = np.zeros(basis.dim)
        self.cholesky = np.eye(basis.dense_dim) / np.sqrt(self.sigma)  # of the dense block of P
        self.light_precision = np.full(len(basis.light_positions), 1.0 / self.sigma)  # P's diagonal at the light modes
        self.mean_iterations = 0  # conjugate-gradient iterations of the last mean (0: a direct solve)
        self._lattice_moments: tuple[np.ndarray, np.ndarray] | None = None

    def _on_grid(self, values: np.ndarray) -> np.ndarray:
        grid = np.zeros(self.shape)
        np.add.at(grid, self.index, values)
        return grid

    def _project(self, grid: np.ndarray) -> np.ndarray:
        """Psi^T v for v on the lattice: [sum v, psi_x^T V psi_y] at the kept modes."""
        px, py = self.basis.on_lattice
        return np.concatenate([[grid.sum()], (px.T @ grid @ py).ravel()])[self.basis.selected]

    def _dense_precision(self, grid: np.ndarray) -> np.ndarray:
        """The dense block of P = I / sigma + Psi^T diag(w) Psi for the weights w on the lattice (all of P when
        every mode is dense)."""
        px, py = self.basis.on_lattice
        py = py[:, :self.basis.dense_ranks[1]]
        nx, ry = px.shape[0], py.shape[1]
        # G_i[b, d] = sum_j w_ij psi_y[j, b] psi_y[j, d]; then P_RBF = sum_i (psi_x[i] psi_x[i]^T) (x) G_i.
        blocks = (py.T[None, :, :] * grid[:, None, :]) @ py  # (n_x, r, r)
        high, low = self.basis.x_pairs
        outer = px[:, high] * px[:, low]  # (n_x, x pairs)
        dim = self.basis.dense_dim
        precision = np.empty((dim, dim))
        precision[1:, 1:] = self.basis.rbf_block(outer.T @ blocks.reshape(nx, ry * ry))
        precision[0, :] = precision[:, 0] = self._project(grid)[self.basis.dense_positions]
        precision[np.diag_indices(dim)] += 1.0 / self.sigma
        return precision

    def _light_diagonal(self, grid: np.ndarray) -> np.ndarray:
        """P's diagonal at the light modes: 1 / sigma + sum_ij w_ij psi_x[i, a]^2 psi_y[j, b]^2."""
        px, py = self.basis.on_lattice
        return 1.0 / self.sigma + ((px**2).T @ grid @ py**2)[self.basis.light_x, self.basis.light_y]

    def _times_precision(self, vector: np.ndarray, grid: np.ndarray) -> np.ndarray:
        """P v = v / sigma + Psi^T (w * Psi v) over every kept mode, by lattice products (never forms P)."""
        return vector / self.sigma + self._project(grid * self._on_lattice(vector))

    def _precondition(self, residual: np.ndarray) -> np.ndarray:
        """The block-diagonal approximation's inverse applied to a residual: the dense block solved by its
        factor, the light modes divided by their diagonal."""
        solved = np.empty_like(residual)
        solved[self.basis.dense_positions] = lapack.dpotrs(self.cholesky, residual[self.basis.dense_positions],
                                                           lower=1)[0]
        solved[self.basis.light_positions] = residual[self.basis.light_positions] / self.light_precision
        return solved

    def _solve_mean(self, grid: np.ndarray) -> np.ndarray:
        """m = P^-1 Psi^T t over every kept mode: directly when all are dense, else by scipy's conjugate
        gradients preconditioned with the block-diagonal approximation, from its own solution (so the mean
        depends on the weights alone: a reloaded map is bit for bit the same), until
        ||P m - Psi^T t|| <= ``MEAN_CG_TOL`` ||Psi^T t||."""
        if len(self.basis.light_positions) == 0:
            self.mean_iterations = 0
            return lapack.dpotrs(self.cholesky, self._rhs, lower=1)[0]
        shape = (self.basis.dim, self.basis.dim)
        precision = LinearOperator(shape, matvec=lambda v: self._times_precision(v, grid), dtype=np.float64)
        approximation = LinearOperator(shape, matvec=self._precondition, dtype=np.float64)
        iterations = [0]
        solution, info = cg(precision, self._rhs, x0=self._precondition(self._rhs), rtol=MEAN_CG_TOL, atol=0.0,
                            M=approximation, maxiter=MEAN_CG_MAX_ITERATIONS,
                            callback=lambda _: iterations.__setitem__(0, iterations[0] + 1))
        if info != 0:
            raise np.linalg.LinAlgError(f"spectral SBHM: the mean's conjugate gradients did not converge in "
                                        f"{MEAN_CG_MAX_ITERATIONS} iterations")
        self.mean_iterations = iterations[0]
        return solution

    def e_step(self, weights: np.ndarray, moments: bool = True) -> SpectralIterate:
        """Factor P's dense block at ``weights`` (all pseudo-observations), solve m, and the latent moments at
        the data (``moments=False``: only the bound's parts; the moments then come back empty). The bound's
        log det P is the block-diagonal approximation's (exact when every mode is dense)."""
        grid = self._on_grid(weights)
        chol, info = lapack.dpotrf(self._dense_precision(grid), lower=1, clean=1, overwrite_a=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"dpotrf failed (info {info})")
        self.cholesky, self.light_precision = chol, self._light_diagonal(grid)
        self.mean = self._solve_mean(grid)
        self._lattice_moments = None
        mean, variance = self.lattice_moments() if moments else (np.zeros(self.shape), np.zeros(self.shape))
        log_det = 2.0 * float(np.sum(np.log(np.diag(chol)))) + float(np.sum(np.log(self.light_precision)))
        return SpectralIterate(mean[self.index], variance[self.index], log_det, float(self._rhs @ self.mean))

    def lattice_moments(self) -> tuple[np.ndarray, np.ndarray]:
        """Latent mean psi^T m and variance at every lattice node, (n_x, n_y) each.

        The dense block's part: with its covariance S_D = L^-T L^-1 (L the block's factor) it is a sum of
        squares over the rows k of B = L^-1 (one triangular inverse, d_D^3 / 3), and each row is a lattice map,

            Var_D a(i, j) = sum_k ((B psi_D)_k(i, j))^2,   (B psi_D)_k(i, j) = B_k0 + (psi_x B_k psi_y^T)_ij
                          = x_i^T H_j x_i,   H_j = sum_k y_kj y_kj^T,   y_kj = [B_k0, (B_k psi_y^T)_.j],

        with B_k the row's RBF part on the (r_x, r_y) grid and x_i = [1, psi_x[i]]: one product per row along
        y, then a (1 + r_x)^2 Gram matrix per y node, O(d_D r_x (r_y + r_x) n_y); S_D is never formed. B is
        lower triangular and the modes are ordered by their x index, so row k involves only the x modes up
        to the k-th's. The light modes add sum_l psi_l(i, j)^2 / P_ll."""
        if self._lattice_moments is None:
            basis = self.basis
            px, py = basis.on_lattice
            (nx, rx), (ny, ry) = px.shape, py.shape
            inverse, info = lapack.dtrtri(self.cholesky, lower=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"dtrtri failed (info {info})")
            light = np.zeros((rx, ry))
            light[basis.light_x, basis.light_y] = 1.0 / self.light_precision
            variance = (px**2) @ light @ (py**2).T
            span_all = basis.dense_ranks[0]
            gram = np.zeros((ny, 1 + span_all, 1 + span_all))  # H_j
            for start in range(0, basis.dense_dim, VARIANCE_ROWS):
                rows = inverse[start:start + VARIANCE_ROWS]
                stop = start + len(rows)  # row k < stop has no entry beyond column stop - 1
                span = 0 if stop < 2 else int(basis.dense_x[stop - 2]) + 1  # x modes that occur
                grid = np.zeros((len(rows), span * ry))
                grid[:, basis.dense_offsets[:stop - 1]] = rows[:, 1:stop]
                along = np.empty((len(rows), 1 + span, ny))  # y_kj, [k, (bias, a), j]
                along[:, 0] = rows[:, :1]
                along[:, 1:] = (grid.reshape(-1, ry) @ py.T).reshape(len(rows), span, ny)
                by_node = along.transpose(2, 0, 1)
                gram[:, :1 + span, :1 + span] += by_node.transpose(0, 2, 1) @ by_node
            lifted = np.concatenate([np.ones((nx, 1)), px[:, :span_all]], axis=1)  # x_i
            variance += np.einsum("ia,jac,ic->ij", lifted, gram, lifted, optimize=True)
            self._lattice_moments = (self._on_lattice(self.mean), variance)
        return self._lattice_moments

    def _on_lattice(self, reduced: np.ndarray) -> np.ndarray:
        """psi^T v at every lattice node for a reduced vector v (d',): v_0 + psi_x V psi_y^T."""
        rx, ry = self.basis.ranks
        grid = self.basis.to_grid(reduced)
        px, py = self.basis.on_lattice
        return grid[0] + px @ grid[1:].reshape(rx, ry) @ py.T

    def moments(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latent mean and variance at any points (read off the lattice's when they are nodes)."""
        index = self.basis.lattice_index(points)
        if index is not None:
            mean, variance = self.lattice_moments()
            return mean[index], variance[index]
        psi = self.basis.features(points)
        projected = solve_triangular(self.cholesky, psi[:, self.basis.dense_positions].T, lower=True,
                                     check_finite=False)
        light = psi[:, self.basis.light_positions]
        return psi @ self.mean, np.einsum("ij,ij->j", projected, projected) + (light**2) @ (1.0 / self.light_precision)

    def covariance_with(self, points: np.ndarray, point: np.ndarray) -> np.ndarray:
        """Cov(a(q), a(point)) = psi(q)^T S psi(point) for every q in ``points`` (nEI's joint quantity), S the
        block approximation's covariance."""
        features = self.basis.features(point[None, :])[0]
        column = np.empty_like(features)
        column[self.basis.dense_positions] = lapack.dpotrs(self.cholesky, features[self.basis.dense_positions],
                                                           lower=1)[0]
        column[self.basis.light_positions] = features[self.basis.light_positions] / self.light_precision
        index = self.basis.lattice_index(points)
        if index is None:
            return self.basis.features(points) @ column
        return self._on_lattice(column)[index]

    def sample_weights(self, z: np.ndarray) -> np.ndarray:
        """Draws of the reduced weights for standard normal z (d', S): m + L^-T z on the dense block,
        m + z / sqrt(P_ll) at the light modes."""
        draws = np.empty_like(z)
        draws[self.basis.dense_positions] = solve_triangular(self.cholesky, z[self.basis.dense_positions],
                                                             lower=True, trans="T", check_finite=False)
        draws[self.basis.light_positions] = z[self.basis.light_positions] / np.sqrt(self.light_precision)[:, None]
        return self.mean[:, None] + draws
