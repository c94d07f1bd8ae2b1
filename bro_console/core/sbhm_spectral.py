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
    Var a(i, j) = psi(i, j)^T S psi(i, j), S = P^-1, by three contractions of S with psi_x and psi_y,

over the tensor grid of the r_x r_y modes that have a kept partner, from which the kept ones are selected.
An E-step costs one d' x d' Cholesky and inverse (d'^3) plus O(n_x r_x^2 r_y^2): independent of how many
points were observed, where the exact data-space form costs (2/3) u^3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack, solve_triangular

from bro_console.core.sbhm_local import lattice_axes


@dataclass(frozen=True)
class SpectralSettings:
    """Attributes:
        tol: the 2D modes (a, b) with sigma e_x,a^2 e_y,b^2 > tol are kept (e the eigenvalues of the axes'
            kernel matrices, sigma the prior variance): the prior variance a mode adds to the latent, summed
            over the lattice's nodes (latent units squared).
    """

    tol: float = 2.5e-4

    def __post_init__(self) -> None:
        if not (0 < self.tol < 1):
            raise ValueError(f"SpectralSettings: need 0 < tol < 1, got {self.tol}")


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
        # modes' per-axis indices.
        self.selected = np.concatenate([[0], 1 + np.flatnonzero(self.kept.ravel())])
        self.mode_x, self.mode_y = np.nonzero(self.kept)
        # P_RBF[k, l] = M[a_k r_x + a_l, b_k r_y + b_l] of M = sum_i (psi_x[i] psi_x[i]^T) (x) G_i (flattened).
        self._gather_x = (self.mode_x[:, None] * self.ranks[0] + self.mode_x[None, :]).ravel()
        self._gather_y = (self.mode_y[:, None] * self.ranks[1] + self.mode_y[None, :]).ravel()
        # One-hot (modes, r_y) of each mode's y index: sums over the modes with a given b.
        self.by_y = np.zeros((len(self.mode_y), self.ranks[1]))
        self.by_y[np.arange(len(self.mode_y)), self.mode_y] = 1.0

    @property
    def ranks(self) -> tuple[int, int]:
        """(r_x, r_y), the modes per axis that have a kept partner (the tensor grid)."""
        return self.on_lattice[0].shape[1], self.on_lattice[1].shape[1]

    @property
    def dim(self) -> int:
        """d' = 1 + the kept modes (the bias first)."""
        return len(self.selected)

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
        """The kept modes' (d'-1, d'-1) block of sum_i (psi_x[i] psi_x[i]^T) (x) G_i from ``products``
        (r_x^2, r_y^2) = [(a, c), (b, d)]."""
        n = len(self.mode_x)
        return products[self._gather_x, self._gather_y].reshape(n, n)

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
    """The reduced posterior N(m, P^-1) over d' weights given pseudo-observations on the lattice.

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
        self.cholesky = np.eye(basis.dim) / np.sqrt(self.sigma)
        self._covariance: np.ndarray | None = None
        self._lattice_moments: tuple[np.ndarray, np.ndarray] | None = None

    def _on_grid(self, values: np.ndarray) -> np.ndarray:
        grid = np.zeros(self.shape)
        np.add.at(grid, self.index, values)
        return grid

    def _project(self, grid: np.ndarray) -> np.ndarray:
        """Psi^T v for v on the lattice: [sum v, psi_x^T V psi_y] at the kept modes."""
        px, py = self.basis.on_lattice
        return np.concatenate([[grid.sum()], (px.T @ grid @ py).ravel()])[self.basis.selected]

    def precision(self, weights: np.ndarray) -> np.ndarray:
        """P = I / sigma + Psi^T diag(weights) Psi, over the tensor grid, then at the kept modes."""
        px, py = self.basis.on_lattice
        (nx, rx), ry = px.shape, py.shape[1]
        grid = self._on_grid(weights)
        # G_i[b, d] = sum_j w_ij psi_y[j, b] psi_y[j, d]; then P_RBF = sum_i (psi_x[i] psi_x[i]^T) (x) G_i.
        blocks = (py.T[None, :, :] * grid[:, None, :]) @ py  # (n_x, r_y, r_y)
        outer = (px[:, :, None] * px[:, None, :]).reshape(nx, rx * rx)
        precision = np.empty((self.basis.dim, self.basis.dim))
        precision[1:, 1:] = self.basis.rbf_block(outer.T @ blocks.reshape(nx, ry * ry))
        precision[0, :] = precision[:, 0] = self._project(grid)
        precision[np.diag_indices(self.basis.dim)] += 1.0 / self.sigma
        return precision

    def e_step(self, weights: np.ndarray, moments: bool = True) -> SpectralIterate:
        """Factor P at ``weights`` (all pseudo-observations), solve m, and the latent moments at the data
        (``moments=False``: only the bound's parts; the moments then come back empty)."""
        chol, info = lapack.dpotrf(self.precision(weights), lower=1, clean=1, overwrite_a=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"dpotrf failed (info {info})")
        self.cholesky = chol
        self.mean = lapack.dpotrs(chol, self._rhs, lower=1)[0]
        self._covariance = self._lattice_moments = None
        mean, variance = self.lattice_moments() if moments else (np.zeros(self.shape), np.zeros(self.shape))
        return SpectralIterate(mean[self.index], variance[self.index], 2.0 * float(np.sum(np.log(np.diag(chol)))),
                               float(self._rhs @ self.mean))

    def covariance(self) -> np.ndarray:
        """S = P^-1 (d', d'), from the factor (cached until the next E-step)."""
        if self._covariance is None:
            inverse, info = lapack.dpotri(self.cholesky, lower=1)  # the lower triangle; above it the factor's 0
            if info != 0:
                raise np.linalg.LinAlgError(f"dpotri failed (info {info})")
            diagonal = np.diag(inverse).copy()
            inverse += inverse.T
            inverse[np.diag_indices(len(diagonal))] = diagonal
            self._covariance = inverse
        return self._covariance

    def lattice_moments(self) -> tuple[np.ndarray, np.ndarray]:
        """Latent mean psi^T m and variance psi^T S psi at every lattice node, (n_x, n_y) each, with S and m
        on the tensor grid (0 at the dropped modes):

            Var a(i, j) = s_00 + 2 psi_x[i]^T S_0. psi_y[j] + sum_bd psi_y[j,b] T_i[b,d] psi_y[j,d],
            T_i[b, d] = sum_ac psi_x[i,a] S[(a,b),(c,d)] psi_x[i,c]   (O(n_x r_x^2 r_y^2))."""
        if self._lattice_moments is None:
            basis = self.basis
            px, py = basis.on_lattice
            (nx, rx), ry = px.shape, py.shape[1]
            mean = self._on_lattice(self.mean)
            cov = self.covariance()
            # rows (a, b) of S's RBF block on the tensor grid (0 at dropped modes), columns the kept modes l
            rows = np.zeros((rx * ry, basis.dim - 1))
            rows[basis.selected[1:] - 1] = cov[1:, 1:]
            half = (px @ rows.reshape(rx, ry * (basis.dim - 1))).reshape(nx, ry, basis.dim - 1)
            # T_i[b, d] = sum_l half[i, b, l] psi_x[i, a_l] [d_l = d]
            blocks = (half * px[:, basis.mode_x][:, None, :]) @ basis.by_y
            quadratic = np.einsum("ibd,jd,jb->ij", blocks, py, py, optimize=True)
            variance = np.maximum(cov[0, 0] + 2.0 * (self._on_lattice(cov[0]) - cov[0, 0]) + quadratic, 0.0)
            self._lattice_moments = (mean, variance)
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
        projected = solve_triangular(self.cholesky, psi.T, lower=True, check_finite=False)
        return psi @ self.mean, np.einsum("ij,ij->j", projected, projected)

    def covariance_with(self, points: np.ndarray, point: np.ndarray) -> np.ndarray:
        """Cov(a(q), a(point)) = psi(q)^T S psi(point) for every q in ``points`` (nEI's joint quantity)."""
        column = self.covariance() @ self.basis.features(point[None, :])[0]
        index = self.basis.lattice_index(points)
        if index is None:
            return self.basis.features(points) @ column
        return self._on_lattice(column)[index]

    def sample_weights(self, z: np.ndarray) -> np.ndarray:
        """Draws m + L^-T z of the reduced weights for standard normal z (d', S)."""
        return self.mean[:, None] + solve_triangular(self.cholesky, z, lower=True, trans="T", check_finite=False)
