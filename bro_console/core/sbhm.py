"""Sequential Bayesian Hilbert Map (paper Sec. "Sequential Bayesian Hilbert Map" and "Updating the SBHM").

The attachment map is a variational Bayesian logistic regression on radial-basis features:

    p(y = 1 | q, w) = sigmoid(w^T phi(q)),
    phi(q) = [1, k(q, x_1), ..., k(q, x_M)],   k(q, x) = exp(-gamma ||q - x||^2),
    w ~ N(m, S).

One time step updates the prior N(m_{t-1}, S_{t-1}) with a dataset D = {(q_i, y_i)} by the EM algorithm of
Jaakkola & Jordan (1997) / Bishop PRML Sec. 10.6 (paper eqs. for m^new, S^new and xi^new):

    E-step:  (S^new)^-1 = S_{t-1}^-1 + 2 sum_i lambda(xi_i) phi_i phi_i^T
             m^new      = S^new ( S_{t-1}^-1 m_{t-1} + sum_i (y_i - 1/2) phi_i )
    M-step:  xi_i^2     = phi_i^T (S^new + m^new m^new^T) phi_i
    lambda(xi) = (sigmoid(xi) - 1/2) / (2 xi),   lambda(0) = 1/8.

The prior (m_{t-1}, S_{t-1}) is held fixed during EM (it is not overwritten inside the loop). xi starts at
0. The map is stored as the precision matrix S^-1 and its Cholesky factor; no explicit inverse is formed.

Observations at the same query point share phi and therefore xi, so the dataset is aggregated per
distinct point: with n_j observations and s_j ones at point j, the sums become
sum_j 2 n_j lambda(xi_j) phi_j phi_j^T and sum_j (s_j - n_j / 2) phi_j, which is algebraically identical
to the per-row formulas and N_e times cheaper for an N_e-member ensemble.

Predictive mean (probit approximation, Bishop PRML eq. 4.154; the paper's squared variance is a typo):

    p(y = 1 | q, m, S) ~= sigmoid( m^T phi / sqrt(1 + pi s2 / 8) ),   s2 = phi^T S phi.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import blas, cho_solve, cholesky, lapack, solve_triangular
from scipy.special import expit, ndtr, ndtri
from scipy.stats import qmc  # at import, not at the first nEI moments: about 0.3-0.5 s no step should pay

from bro_console.core.sbhm_local import LocalPosterior, LocalSettings, PriorKernel, lattice_axes
from bro_console.core.sbhm_spectral import SpectralBasis, SpectralPosterior, SpectralSettings

_DENSE_KEYS = ("mean", "precision")
_DATA_KEYS = ("data_points", "data_weights", "data_targets")
SOLVERS = ("auto", "data", "weight", "local", "spectral")
LOCAL_MIN_DIM = 1600
"""``solver="auto"`` takes the local E-step (:mod:`bro_console.core.sbhm_local`) from this many weights on
(benchmarks/bench_sbhm.py: below it the exact data-space form takes well under a second, so the exact posterior
is kept there) ..."""
LOCAL_MAX_PRIOR_VARIANCE = 1.0
"""... when the hinges form a lattice and the prior variance is at most this (its windowed variances err by
less than 1e-3 there; under the paper's 1e4 by 1e-2 to 1e-1, so "auto" stays exact)."""
LOCAL_LOOSE_CG_TOL = 1e-3
"""The local EM's first E-steps solve to this relative residual, later ones to ``LOCAL_CG_PER_CHANGE`` times the
last xi change, never below ``LocalSettings.cg_tol`` (and the kept posterior always to ``cg_tol``)."""
LOCAL_CG_PER_CHANGE = 1e-2
SPECTRAL_MAX_SHARE = 0.35
"""``solver="auto"`` takes the spectral E-step (:mod:`bro_console.core.sbhm_spectral`) when the hinge lattice's
eigenbasis keeps at most this share of the weights: a lattice finer than its RBF (2.5 mm at gamma = 1e4: 0.17
under sigma = 1, 0.28 under 1e4; 5 mm keeps 0.55-0.89, so the 5 mm scenes and their studies are unchanged) ..."""
SPECTRAL_DATA_RATIO = 1.5
"""... and the exact data-space form would cost more: (2/3) u^3 > d_D^3 (d_D the spectral posterior's dense
block; one factorisation and triangular inverse, plus lattice products of the same order), i.e. u^3 > 1.5 d_D^3."""


@dataclass(frozen=True)
class SBHMUpdateResult:
    """Summary of one :meth:`SBHM.update` (one time step).

    Attributes:
        n_observations: rows of D used (after validation).
        n_unique_points: distinct query points the rows were aggregated to.
        iterations: EM iterations run (E-step followed by M-step).
        max_xi_change: largest |xi_new - xi_old| in the last M-step (inf if no M-step ran).
        converged: True when ``tol`` was given and ``max_xi_change < tol`` stopped the loop.
        elbo: the evidence lower bound L(xi) of each iteration's E-step posterior (Bishop PRML eq. 10.159,
            the prior being this update's N(m_{t-1}, S_{t-1})); EM never decreases it. The last entry is
            the committed posterior's (see ``bound``):

                L = 1/2 ln(|S| / |S_{t-1}|) + 1/2 m^T S^-1 m - 1/2 m_{t-1}^T S_{t-1}^-1 m_{t-1}
                    + sum_i [ln sigmoid(xi_i) - xi_i / 2 + lambda(xi_i) xi_i^2].
        mean_norm: ||m|| of each iteration's E-step posterior mean (the weights' growth).
        bound: L of the committed posterior (the last ``elbo`` entry, except after a rejected
            extrapolation of the accelerated EM, which falls back to an earlier iterate).
    """

    n_observations: int
    n_unique_points: int
    iterations: int
    max_xi_change: float
    converged: bool
    elbo: tuple[float, ...] = ()
    mean_norm: tuple[float, ...] = ()
    bound: float = float("nan")


@dataclass(frozen=True)
class EMSettings:
    """How a map is set up and updated: the initial prior and the EM of every update (issue 21).

    Attributes:
        prior_variance: sigma of the initial prior S_0 = sigma I.
        max_iterations: EM iterations per update (the budget when ``tol`` is set).
        tol: stop once max |xi_new - xi_old| < tol; None runs ``max_iterations`` (the paper's method).
        accelerate: SQUAREM extrapolation of the EM map (same fixed point, fewer iterations).
        warm_start: start xi from the previous update's values (see :meth:`SBHM.update`).
    """

    prior_variance: float = 1e4
    max_iterations: int = 20
    tol: float | None = None
    accelerate: bool = False
    warm_start: bool = False

    def __post_init__(self) -> None:
        if not (np.isfinite(self.prior_variance) and self.prior_variance > 0):
            raise ValueError(f"EMSettings: prior_variance must be positive, got {self.prior_variance}")
        if self.max_iterations < 1 or (self.tol is not None and not self.tol > 0):
            raise ValueError("EMSettings: max_iterations must be >= 1 and tol None or positive")


EM_PRESETS: dict[str, EMSettings] = {
    # The paper's method: 20 iterations from xi = 0 under the wide prior of public BHM code; not converged.
    "paper": EMSettings(),
    # Converged EM under the prior variance the evidence chooses (docs/results/em_settings.md).
    "converged": EMSettings(prior_variance=1.0, max_iterations=500, tol=1e-3, accelerate=True),
}
"""Named EM settings: ``paper`` reproduces the paper, ``converged`` is ours (issue 21)."""


@dataclass(frozen=True, eq=False)
class PredictiveMoments:
    """Deterministic predictive moments of f(q) = sigmoid(a(q)), a(q) = w^T phi(q), at N query points.

    Everything EI, UCB, BALD and nEI need, deterministic (:meth:`SBHM.predictive_moments`):

    Attributes:
        mu: (N,) probit-approximated predictive mean (paper; what the incision rule thresholds).
        variance: (N,) exact marginal Var f(q) (Gauss-Hermite quadrature over a(q)).
        best_index: q+ = argmax mu over all N points.
        difference_variance_of: () -> (N,) Var[f(q) - f(q+)], called once, on the first read of
            :attr:`difference_variance` (only nEI needs it: on a 2.5 mm grid it is 0.1 s of a step).
        latent_mean, latent_variance: (N,) m^T phi and phi^T S phi, or None when the moments were built
            from a covariance matrix (:meth:`from_covariance`), i.e. without the map.
    """

    mu: np.ndarray
    variance: np.ndarray
    best_index: int
    difference_variance_of: Callable[[], np.ndarray] = field(repr=False)
    latent_mean: np.ndarray | None = None
    latent_variance: np.ndarray | None = None

    @property
    def std(self) -> np.ndarray:
        """sqrt(variance), (N,)."""
        return np.sqrt(np.maximum(self.variance, 0.0))

    @functools.cached_property
    def difference_variance(self) -> np.ndarray:
        """(N,) Var[f(q) - f(q+)], nEI's sigma_hat^2 (from the map: fixed quasi-Monte-Carlo over the exact
        bivariate latent, common random numbers and no generator; 0 at q+), computed on first read."""
        return self.difference_variance_of()

    @classmethod
    def from_covariance(cls, mu: np.ndarray, cov: np.ndarray) -> "PredictiveMoments":
        """Moments read off a predictive mean and an (N, N) covariance of f (e.g. a Monte-Carlo one), or (N,)
        marginal variances alone (nEI's difference variance then takes f(q) and f(q+) as uncorrelated)."""
        mu = np.asarray(mu, dtype=np.float64)
        cov = np.asarray(cov, dtype=np.float64)
        best = int(np.argmax(mu))
        diag = np.diag(cov).copy() if cov.ndim == 2 else cov.copy()
        cross = cov[:, best] if cov.ndim == 2 else np.where(np.arange(len(diag)) == best, diag, 0.0)
        difference = diag + diag[best] - 2.0 * cross
        return cls(mu, diag, best, lambda: difference)


_NODES_PER_PIECE = 64
_REMAINDER_SUPPORT = 40.0  # |sigmoid(a) - step(a)| < e^-40 beyond
_TAIL_SDS = 10.0  # the normal's mass beyond 10 sd is below 1e-23
_QMC_POINTS = 2048
_QMC_SEED = 20210
_JOINT_CHUNK = 256


def sigmoid_gaussian_expectations(mean: np.ndarray, variance: np.ndarray,
                                  n_nodes: int = _NODES_PER_PIECE) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """E[sigmoid(a)], E[sigmoid(a)^2] and E[H(sigmoid(a))] for a ~ N(mean, variance), elementwise.

    Each g in {sigmoid, sigmoid^2, H o sigmoid} is split into its step limit and a remainder that is
    smooth on each side of 0 and below e^-40 beyond |a| = 40:

        E g(a) = g(+inf) Phi(m / s) + g(-inf) Phi(-m / s) + int r(a) N(a; m, s^2) da,

    the last integral by Gauss-Legendre with ``n_nodes`` nodes on each of [lo, 0] and [0, hi],
    lo = max(m - 10 s, -40), hi = min(m + 10 s, 40). Unlike Gauss-Hermite this stays accurate when s is
    far larger than sigmoid's unit width (a map that has seen nothing has s of order 100). s < 1e-6
    returns g(m).

    Returns:
        (N,) each.
    """
    mean = np.asarray(mean, dtype=np.float64)
    sd = np.sqrt(np.maximum(np.asarray(variance, dtype=np.float64), 0.0))
    t, w = np.polynomial.legendre.leggauss(n_nodes)
    lo = np.maximum(mean - _TAIL_SDS * sd, -_REMAINDER_SUPPORT)
    hi = np.minimum(mean + _TAIL_SDS * sd, _REMAINDER_SUPPORT)
    upper = ndtr(mean / np.where(sd > 0, sd, 1.0))
    first = upper.copy()
    second = upper.copy()
    entropy = np.zeros_like(mean)
    for start, stop in ((lo, np.minimum(hi, 0.0)), (np.maximum(lo, 0.0), hi)):
        half = np.maximum(stop - start, 0.0) / 2.0
        a = (start + half)[:, None] + half[:, None] * t[None, :]
        density = np.exp(-0.5 * ((a - mean[:, None]) / np.where(sd > 0, sd, 1.0)[:, None]) ** 2)
        weight = half[:, None] * w[None, :] * density / (np.sqrt(2.0 * np.pi) * np.where(sd > 0, sd, 1.0))[:, None]
        right = a > 0
        tail = sigmoid(-np.abs(a))  # sigmoid(a) on the left, 1 - sigmoid(a) on the right: no cancellation
        first += np.sum(weight * np.where(right, -tail, tail), axis=1)
        second += np.sum(weight * np.where(right, -tail * (2.0 - tail), tail * tail), axis=1)
        entropy += np.sum(weight * _logistic_entropy(a), axis=1)
    point = sd < 1e-6
    if point.any():
        p = sigmoid(mean[point])
        first[point], second[point], entropy[point] = p, p * p, _logistic_entropy(mean[point])
    return first, second, entropy


def _logistic_entropy(a: np.ndarray) -> np.ndarray:
    """H(sigmoid(a)) = sigmoid(a) softplus(-a) + sigmoid(-a) softplus(a), in nats, free of log(0)."""
    return sigmoid(a) * np.logaddexp(0.0, -a) + sigmoid(-a) * np.logaddexp(0.0, a)


def sigmoid_gaussian_moments(mean: np.ndarray, variance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """E[sigmoid(a)] and Var[sigmoid(a)] in [0, 0.25] for a ~ N(mean, variance), elementwise
    (:func:`sigmoid_gaussian_expectations`)."""
    first, second, _ = sigmoid_gaussian_expectations(mean, variance)
    return first, np.clip(second - first * first, 0.0, 0.25)


def sigmoid_gaussian_difference_variance(mean: np.ndarray, variance: np.ndarray, cross: np.ndarray,
                                          best: int) -> np.ndarray:
    """Var[sigmoid(a_j) - sigmoid(a_b)] for jointly Gaussian latents, each j against one point b = ``best``.

    With a_b = m_b + s_b z_1 and a_j = m_j + (c_j / s_b) z_1 + sqrt(s_j^2 - c_j^2 / s_b^2) z_2
    (z_1, z_2 independent standard normal, c_j = Cov(a_j, a_b)), the variance of the difference is the
    sample variance over a fixed set of 2048 scrambled-Sobol points (z_1, z_2): randomised quasi-Monte-Carlo
    with one fixed scramble, i.e. common random numbers for every point, every step and every run. The same
    latent moments therefore give bit-identical values (no generator is involved), exactly 0 at j = b.

    Args:
        mean, variance: (N,) latent moments; cross: (N,) Cov(a_j, a_b); best: index b.
    """
    z = _joint_normal_points()
    s_b = float(np.sqrt(max(variance[best], 0.0)))
    f_b = sigmoid(mean[best] + s_b * z[:, 0])
    loading = cross / s_b if s_b > 0 else np.zeros_like(cross)
    residual = np.sqrt(np.maximum(variance - loading**2, 0.0))
    result = np.empty(mean.shape[0])
    for start in range(0, mean.shape[0], _JOINT_CHUNK):  # (chunk, points) at a time: bounded memory
        rows = slice(start, start + _JOINT_CHUNK)
        a = mean[rows, None] + loading[rows, None] * z[None, :, 0] + residual[rows, None] * z[None, :, 1]
        result[rows] = np.var(expit(a) - f_b[None, :], axis=1)  # scipy's logistic: as stable, 5x faster here
    result[best] = 0.0
    return result


@functools.lru_cache(maxsize=1)
def _joint_normal_points() -> np.ndarray:
    """(2048, 2) standard-normal quasi-random points: one fixed scrambled Sobol sequence."""
    uniform = qmc.Sobol(d=2, scramble=True, seed=_QMC_SEED).random(_QMC_POINTS)
    return ndtri(np.clip(uniform, 1e-12, 1.0 - 1e-12))


@functools.lru_cache(maxsize=4)
def _shared_spectral_basis(hinges: bytes, shape: tuple[int, ...], gamma: float, sigma: float,
                           settings: SpectralSettings) -> SpectralBasis:
    """One :class:`SpectralBasis` per hinge lattice, gamma, sigma and settings, shared by every map that has them
    (the basis is read-only; the loop copies its map each step and the console rebuilds each record's, and
    building it takes about 30 ms on the 2.5 mm BOX grid)."""
    return SpectralBasis(np.frombuffer(hinges, dtype=np.float64).reshape(shape), gamma, sigma, settings)


def with_marginal_variances(cov: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """D R D: the correlations R of ``cov`` (e.g. Monte-Carlo) with ``variance`` on the diagonal.

    Positive semi-definite when ``cov`` is; a row whose own variance is 0 keeps only its diagonal.

    Args:
        cov: (N, N) covariance.  variance: (N,) exact marginal variances (``PredictiveMoments.variance``).
    """
    diag = np.diag(cov)
    scale = np.where(diag > 0.0, np.sqrt(np.maximum(variance, 0.0) / np.where(diag > 0.0, diag, 1.0)), 0.0)
    result = cov * scale[:, None] * scale[None, :]
    np.fill_diagonal(result, np.maximum(variance, 0.0))
    return result


@dataclass(frozen=True, eq=False)
class _EMIterate:
    """One E+M step: the new xi, and the E-step posterior's parts of the bound (see :func:`_bound_constant`)."""

    xi: np.ndarray
    log_det_ratio: float  # log |S| - log |S_0|
    rhs_dot_mean: float  # rhs^T m = m^T S^-1 m
    mean_norm: float  # ||m||


class _EMRun:
    """Book-keeping of one EM run: the trace, the iteration budget and the convergence test."""

    def __init__(self, max_iterations: int, tol: float | None) -> None:
        self.max_iterations, self.tol = max_iterations, tol
        self.elbo: list[float] = []
        self.norms: list[float] = []
        self.change, self.converged, self.bound = np.inf, False, -np.inf
        self.posterior_xi = self.xi = np.zeros(0)

    @property
    def iterations(self) -> int:
        return len(self.elbo)

    @property
    def done(self) -> bool:
        return self.converged or self.iterations >= self.max_iterations

    def record(self, xi_in: np.ndarray, xi_out: np.ndarray, bound: float, norm: float) -> None:
        self.elbo.append(bound)
        self.norms.append(norm)
        self.change = float(np.max(np.abs(xi_out - xi_in)))
        self.posterior_xi, self.xi, self.bound = xi_in, xi_out, bound
        self.converged = self.tol is not None and self.change < self.tol

    def revert(self, xi_in: np.ndarray, xi_out: np.ndarray, bound: float) -> None:
        """Back to an earlier iterate (a rejected extrapolation): its posterior is the one kept."""
        self.change = float(np.max(np.abs(xi_out - xi_in)))
        self.posterior_xi, self.xi, self.bound = xi_in, xi_out, bound


EMMap = Callable[[np.ndarray], tuple[np.ndarray, float]]
"""xi -> (F(xi), merit): SQUAREM keeps an extrapolation only if its merit is at least plain EM's (the bound
L for the exact solvers; minus the largest xi change for the local one)."""


def _plain_em(em_map: EMMap, xi: np.ndarray, run: _EMRun) -> None:
    """xi_{k+1} = F(xi_k) until the budget or the tolerance (the paper's EM)."""
    while not run.done:
        xi, _ = em_map(xi)


def _squarem(em_map: EMMap, xi: np.ndarray, run: _EMRun) -> None:
    """SQUAREM (Varadhan & Roland 2008, scheme S3) on the EM map F of xi, safeguarded by the bound.

    From xi_0: xi_1 = F(xi_0), xi_2 = F(xi_1), r = xi_1 - xi_0, v = xi_2 - 2 xi_1 + xi_0,
    alpha = min(-||r|| / ||v||, -1), xi' = |xi_0 - 2 alpha r + alpha^2 v| (the bound depends on xi^2 only),
    then one stabilising step F(xi'). The extrapolation is kept only when L(xi') >= L(xi_1), which plain
    EM already reached; otherwise the cycle falls back to xi_2. So the bound never ends below plain EM's
    after as many cycles, and the fixed point (xi = F(xi)) is the same; only its iterations are fewer.
    Every F counts as one iteration and every F runs the convergence test.
    """
    while not run.done:
        xi_1, _ = em_map(xi)
        if run.done:
            return
        xi_2, bound_1 = em_map(xi_1)
        if run.done:
            return
        r, v = xi_1 - xi, xi_2 - 2.0 * xi_1 + xi
        v_norm = float(np.linalg.norm(v))
        if v_norm == 0.0:
            xi = xi_2
            continue
        alpha = min(-float(np.linalg.norm(r)) / v_norm, -1.0)
        extrapolated = np.abs(xi - 2.0 * alpha * r + alpha**2 * v)
        stabilised, bound = em_map(extrapolated)
        if bound >= bound_1:
            xi = stabilised
        else:
            run.revert(xi_1, xi_2, run.elbo[-2])  # the bound recorded for xi_1's posterior
            xi = xi_2


def _bound_constant(xi: np.ndarray) -> np.ndarray:
    """ln sigmoid(xi) - xi / 2 + lambda(xi) xi^2 per observation (Bishop PRML eq. 10.159's sum)."""
    xi = np.abs(np.asarray(xi, dtype=np.float64))
    return -np.logaddexp(0.0, -xi) - xi / 2.0 + jaakkola_lambda(xi) * xi**2


def jaakkola_lambda(xi: np.ndarray) -> np.ndarray:
    """lambda(xi) = (sigmoid(xi) - 1/2) / (2 xi) with its limit 1/8 at xi = 0.

    Uses sigmoid(x) - 1/2 = tanh(x / 2) / 2, i.e. lambda = tanh(xi / 2) / (4 xi), which has no
    cancellation for small xi; below 1e-6 the Taylor value 1/8 - xi^2 / 96 is exact to double precision.
    """
    xi = np.abs(np.asarray(xi, dtype=np.float64))
    small = xi < 1e-6
    safe = np.where(small, 1.0, xi)
    return np.where(small, 0.125 - xi**2 / 96.0, np.tanh(safe / 2.0) / (4.0 * safe))


def _lower_cholesky(matrix: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor from the lower triangle, always on a Fortran-ordered copy so the same
    matrix gives bit-identical factors wherever it comes from (a C-ordered input would be factorised
    as its transpose, with a different rounding order)."""
    return np.tril(cholesky(np.asfortranarray(matrix), lower=True, check_finite=False))


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Numerically stable logistic function."""
    x = np.asarray(x, dtype=np.float64)
    return np.exp(-np.logaddexp(0.0, -x))


class SBHM:
    """Sequential Bayesian Hilbert Map over a fixed set of RBF hinge points.

    Args:
        hinge_points: (M, D) float64, metres, scene frame (D = 2 or 3). In bro-console the hinge points
            are the query points.
        gamma: RBF width gamma in m^-2 (1e4 = length scale of about 7 mm, SPEC section 2).
        prior_variance: sigma of the initial prior S_0 = sigma I (m_0 = 0). 1e4 as in public BHM code.

    Learned state: ``mean`` (M+1,) and ``precision`` (M+1, M+1), bias weight first; ``xi_points`` and
    ``xi_values``, the variational parameters of the last update (used only by ``warm_start``); and the
    pseudo-observations every update added (``data_points`` (u, D), ``data_weights`` w and ``data_targets``
    t, summed per distinct point), which determine the posterior exactly (:mod:`bro_console.core.sbhm_local`):

        S^-1 = I / sigma + Phi_X^T diag(w) Phi_X,   S^-1 m = Phi_X^T t.

    After a ``solver="local"`` update the map holds only the pseudo-observations (``local`` is set): its
    moments come from the windowed E-step, and ``mean`` and ``precision`` are built from the
    pseudo-observations when asked (exact, O(d^3)). A map restored from a state without them (saved before
    issue 25) cannot take the local solver. After a ``solver="spectral"`` update (``spectral`` is set) the
    same holds with the moments from the reduced posterior of :mod:`bro_console.core.sbhm_spectral`.
    """

    def __init__(self, hinge_points: np.ndarray, gamma: float = 1e4, prior_variance: float = 1e4) -> None:
        hinges = np.asarray(hinge_points, dtype=np.float64)
        if hinges.ndim != 2 or hinges.shape[0] == 0 or hinges.shape[1] not in (2, 3):
            raise ValueError(f"hinge_points must have shape (M, 2) or (M, 3) with M >= 1, got {hinges.shape}")
        if not np.all(np.isfinite(hinges)):
            raise ValueError("hinge_points contain NaN or inf")
        if not (np.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma must be a positive finite number, got {gamma}")
        if not (np.isfinite(prior_variance) and prior_variance > 0):
            raise ValueError(f"prior_variance must be a positive finite number, got {prior_variance}")
        self.hinge_points = hinges
        self.gamma = float(gamma)
        self.prior_variance = float(prior_variance)
        # m, S^-1 and its Cholesky factor are built on first use (a local update never needs them).
        self._mean: np.ndarray | None = None
        self._precision: np.ndarray | None = None
        self.n_updates = 0
        self._cholesky: np.ndarray | None = None
        self._initial_prior = True  # mean 0, precision I / sigma: no update has changed them
        # xi at the distinct points of the last update (for warm starts).
        self.xi_points = np.zeros((0, hinges.shape[1]))
        self.xi_values = np.zeros(0)
        self.data_points: np.ndarray | None = np.zeros((0, hinges.shape[1]))
        self.data_weights = np.zeros(0)
        self.data_targets = np.zeros(0)
        self.local: LocalSettings | None = None  # set while the map holds the windowed posterior
        self._local_posterior: LocalPosterior | None = None
        self._local_solution: tuple[np.ndarray, np.ndarray] | None = None  # a loaded state's (x, h)
        self.spectral: SpectralSettings | None = None  # set while the map holds the reduced posterior
        self._spectral_posterior: SpectralPosterior | None = None
        self._spectral_basis: SpectralBasis | None = None

    @property
    def dim(self) -> int:
        """Number of weights d = M + 1."""
        return self.hinge_points.shape[0] + 1

    @property
    def mean(self) -> np.ndarray:
        """Posterior mean m (d,) of the weights (after a local update: solved from the pseudo-observations)."""
        if self._mean is None:
            self._dense_from_data()
        assert self._mean is not None
        return self._mean

    @property
    def precision(self) -> np.ndarray:
        """Posterior precision S^-1 (d, d) (after a local update: built from the pseudo-observations)."""
        if self._precision is None:
            self._dense_from_data()
        assert self._precision is not None
        return self._precision

    def _dense_from_data(self) -> None:
        """m and S^-1 from the pseudo-observations: S^-1 = I / sigma + Phi_X^T W Phi_X, S^-1 m = Phi_X^T t."""
        assert self.data_points is not None
        if len(self.data_points) == 0:  # the initial prior
            self._mean, self._precision = np.zeros(self.dim), np.eye(self.dim) / self.prior_variance
            self._cholesky = np.eye(self.dim) / np.sqrt(self.prior_variance)
            return
        phi = self._features(self.data_points)
        scaled = phi * np.sqrt(self.data_weights)[:, None]
        precision = scaled.T @ scaled
        precision[np.diag_indices(self.dim)] += 1.0 / self.prior_variance
        self._cholesky = _lower_cholesky(precision)
        self._mean = cho_solve((self._cholesky, True), phi.T @ self.data_targets, check_finite=False)
        self._precision = precision

    # ------------------------------------------------------------------ features and validation
    def _check_points(self, points: np.ndarray, name: str = "points") -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)
        dim = self.hinge_points.shape[1]
        if pts.ndim != 2 or pts.shape[1] != dim:
            raise ValueError(f"{name} must have shape (n, {dim}) like hinge_points, got {pts.shape}")
        bad = ~np.all(np.isfinite(pts), axis=1)
        if bad.any():
            raise ValueError(f"{name} contain NaN or inf at row {int(np.flatnonzero(bad)[0])}")
        return pts

    def features(self, points: np.ndarray) -> np.ndarray:
        """phi(q) = [1, exp(-gamma ||q - x_1||^2), ..., exp(-gamma ||q - x_M||^2)].

        Args:
            points: (n, D) float64, metres, same frame and dimension as the hinge points.

        Returns:
            (n, M+1) float64 feature matrix.
        """
        pts = self._check_points(points)
        return self._features(pts)

    def _features(self, pts: np.ndarray) -> np.ndarray:
        sq = (
            np.sum(pts**2, axis=1)[:, None]
            + np.sum(self.hinge_points**2, axis=1)[None, :]
            - 2.0 * pts @ self.hinge_points.T
        )
        phi = np.empty((pts.shape[0], self.dim))
        phi[:, 0] = 1.0
        np.exp(-self.gamma * np.maximum(sq, 0.0), out=phi[:, 1:])
        return phi

    def cholesky_factor(self) -> np.ndarray:
        """Lower Cholesky factor L of the precision, S^-1 = L L^T (cached)."""
        if self._cholesky is None and self._precision is None:
            self._dense_from_data()
        if self._cholesky is None:
            self._cholesky = _lower_cholesky(self.precision)
        return self._cholesky

    # ------------------------------------------------------------------ update
    def update(
        self,
        points: np.ndarray,
        labels: np.ndarray,
        n_iter: int = 20,
        tol: float | None = None,
        warm_start: bool = False,
        accelerate: bool = False,
        solver: str = "auto",
        local_settings: LocalSettings | None = None,
        spectral_settings: SpectralSettings | None = None,
    ) -> SBHMUpdateResult:
        """One time step: posterior of the current map given the dataset D = (points, labels).

        Args:
            points: (n, D) float64, metres; repeated rows (one per ensemble member) are aggregated.
            labels: (n,) values in {0, 1} (bool, int or float).
            n_iter: maximum number of EM iterations (the paper's method uses 20).
            tol: stop early once max |xi_new - xi_old| < tol (changes the posterior; see SPEC section 2).
            warm_start: start xi at each point from its final value in the previous update (0 for points
                not seen before) instead of 0. With ``tol`` this reaches the same fixed point in fewer
                iterations; it is not the paper's 20-iteration method (which starts from 0).
            accelerate: SQUAREM extrapolation of the EM map (:func:`_squarem`): the same fixed point in
                fewer iterations; meant with ``tol`` (not the paper's method). The local solver safeguards it
                by the residual (:meth:`_local_em`).
            solver: "data" (the u x u data-space form, (2/3) u^3 per iteration), "weight" (the d x d
                weight-space form, 2 u d^2 + d^3 / 3: the reference), "local" (the windowed E-step of
                :mod:`bro_console.core.sbhm_local` with ``local_settings``: exact means, windowed variances,
                linear in the number of points), "spectral" (the d' weights of the hinge lattice's per-axis
                eigenbasis, :mod:`bro_console.core.sbhm_spectral` with ``spectral_settings``: the mean exact
                to the dropped modes' prior variance, the covariance exact on its dense block, for a lattice
                finer than its RBF and points on it) or "auto":
                "spectral" when the map has its pseudo-observations, the points lie on the hinge lattice,
                its basis keeps at most ``SPECTRAL_MAX_SHARE`` of the weights and u^3 > ``SPECTRAL_DATA_RATIO``
                d_D^3; else "local" from ``LOCAL_MIN_DIM`` weights on when the
                hinges form a lattice, the prior variance is at most ``LOCAL_MAX_PRIOR_VARIANCE`` and the map
                has its pseudo-observations, else data space when the update has
                fewer distinct points u than weights d, else weight space. "data" and "weight" are exact; they
                agree to rounding.
            local_settings: tiles and halo of the local solver (default ``LocalSettings()``).
            spectral_settings: the spectral solver's truncation and dense block (default ``SpectralSettings()``).

        Returns:
            An :class:`SBHMUpdateResult`. An empty dataset (n = 0) is a documented no-op: the map is
            unchanged and the result reports 0 observations.

        Raises:
            ValueError: on NaN/inf points, labels outside {0, 1}, mismatched lengths or wrong dimension;
                the map is left unchanged.
        """
        pts = self._check_points(points)
        y = np.asarray(labels)
        if y.ndim != 1 or y.shape[0] != pts.shape[0]:
            raise ValueError(f"labels must have shape ({pts.shape[0]},) to match points, got {y.shape}")
        if not isinstance(n_iter, (int, np.integer)) or n_iter < 1:
            raise ValueError(f"n_iter must be a positive integer, got {n_iter!r}")
        if tol is not None and not (np.isfinite(tol) and tol > 0):
            raise ValueError(f"tol must be None or a positive number, got {tol}")
        if y.dtype.kind not in "biuf":
            raise ValueError(f"labels must be numeric 0/1, got dtype {y.dtype}")
        bad = ~((y == 0) | (y == 1))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(f"labels must be 0 or 1, got {y[i]} at index {i}")
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if pts.shape[0] == 0:
            return SBHMUpdateResult(0, 0, 0, 0.0, False)

        unique, inverse = np.unique(pts, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        counts = np.bincount(inverse, minlength=unique.shape[0]).astype(np.float64)
        ones = np.bincount(inverse, weights=y.astype(np.float64), minlength=unique.shape[0])
        xi_init = self._remembered_xi(unique) if warm_start else np.zeros(unique.shape[0])
        spectral_settings = spectral_settings or SpectralSettings()
        if solver == "auto":
            solver = self.auto_solver(unique.shape[0], unique, spectral_settings)
        if solver in ("local", "spectral") and self.data_points is None:
            raise ValueError(f"solver={solver!r} needs the map's pseudo-observations (a state saved before issue 25 "
                             "has none)")
        merged = self._merged_data(unique, counts, ones)
        if solver == "spectral":
            basis = self.spectral_basis(spectral_settings)
            assert merged is not None
            if basis.lattice_index(merged[0]) is None:
                raise ValueError("solver='spectral' needs every point on the hinge lattice")
            reduced, run = self._spectral_em(basis, merged, counts, ones, n_iter, tol, xi_init, accelerate)
        elif solver == "local":
            posterior, run = self._local_em(merged, counts, n_iter, tol, xi_init, accelerate,
                                            local_settings or LocalSettings())
        else:
            mean, precision, chol, run = self._em(self._features(unique), counts, ones, n_iter, tol, xi_init,
                                                  accelerate, solver == "data")
        # Commit the new state only after every step succeeded (bad input never half-applies).
        self.local = self._local_posterior = self.spectral = self._spectral_posterior = None
        if solver == "local":
            self._mean = self._precision = self._cholesky = None
            self.local, self._local_posterior, self._local_solution = posterior.settings, posterior, None
        elif solver == "spectral":
            self._mean = self._precision = self._cholesky = None
            self.spectral, self._spectral_posterior = spectral_settings, reduced
        else:
            self._mean, self._precision, self._cholesky = mean, precision, chol
        if merged is not None:
            points, weights, targets, current = merged
            weights = weights.copy()
            weights[current] += 2.0 * counts * jaakkola_lambda(run.posterior_xi)
            self.data_points, self.data_weights, self.data_targets = points, weights, targets
        self._initial_prior = False
        self.xi_points, self.xi_values = unique, run.xi
        self.n_updates += 1
        return SBHMUpdateResult(int(pts.shape[0]), int(unique.shape[0]), run.iterations, run.change, run.converged,
                                tuple(run.elbo), tuple(run.norms), run.bound)

    def auto_solver(self, n_points: int, points: np.ndarray | None = None,
                    spectral_settings: SpectralSettings | None = None) -> str:
        """The solver ``solver="auto"`` takes for an update with ``n_points`` distinct points (see :meth:`update`);
        "spectral" only when ``points`` (the update's, all on the hinge lattice) are given."""
        if points is not None and self.data_points is not None:
            try:
                basis = self.spectral_basis(spectral_settings or SpectralSettings())
            except ValueError:
                basis = None
            if (basis is not None and basis.dim <= SPECTRAL_MAX_SHARE * self.dim
                    and float(n_points) ** 3 > SPECTRAL_DATA_RATIO * float(basis.dense_dim) ** 3
                    and basis.lattice_index(points) is not None
                    and (len(self.data_points) == 0 or basis.lattice_index(self.data_points) is not None)):
                return "spectral"
        if (self.dim >= LOCAL_MIN_DIM and self.prior_variance <= LOCAL_MAX_PRIOR_VARIANCE
                and self.data_points is not None and lattice_axes(self.hinge_points) is not None):
            return "local"
        return "data" if n_points < self.dim else "weight"

    def _merged_data(self, unique: np.ndarray, counts: np.ndarray,
                     ones: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """The pseudo-observations with this update's points added: (points, weights so far, targets with
        this update's s - n / 2, index of each of this update's points); None without pseudo-observations."""
        if self.data_points is None:
            return None
        n_before = self.data_points.shape[0]
        points, inverse = np.unique(np.concatenate([self.data_points, unique]), axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        weights = np.bincount(inverse[:n_before], weights=self.data_weights, minlength=len(points)).astype(np.float64)
        targets = np.bincount(inverse, weights=np.concatenate([self.data_targets, ones - 0.5 * counts]),
                              minlength=len(points)).astype(np.float64)
        return points, weights, targets, inverse[n_before:]

    def _local_em(
        self,
        merged: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None,
        counts: np.ndarray,
        n_iter: int,
        tol: float | None,
        xi_init: np.ndarray,
        accelerate: bool,
        settings: LocalSettings,
    ) -> tuple[LocalPosterior, "_EMRun"]:
        """The EM of :meth:`_em` with the windowed E-step (:class:`LocalPosterior`) over all pseudo-observations.

        xi^2 = Var a_j + (E a_j)^2 at this update's points, the moments from each point's window. The bound
        is the module docstring's L less the terms of the previous posterior (constant during the update),
        with log det M summed over the tiles' blocks given their halos. That approximate bound need not rise
        at every windowed EM step, so SQUAREM (``accelerate``) keeps an extrapolation by the residual instead:
        when max |F(xi') - xi'| is at most plain EM's max |F(xi_1) - xi_1| (a bound-safeguarded SQUAREM ran
        500 iterations without converging on the 2.5 mm BOX).
        """
        assert merged is not None
        points, base, targets, current = merged
        posterior = LocalPosterior(self.prior_kernel(), points, targets, settings, self.tiling_bounds())
        run = _EMRun(n_iter, tol)

        def weights_at(xi: np.ndarray) -> np.ndarray:
            weights = base.copy()
            weights[current] += 2.0 * counts * jaakkola_lambda(xi)
            return weights

        def em_map(xi: np.ndarray) -> tuple[np.ndarray, float]:
            tolerance = min(LOCAL_LOOSE_CG_TOL, max(settings.cg_tol, LOCAL_CG_PER_CHANGE * run.change))
            iterate = posterior.e_step(weights_at(xi), tolerance=tolerance, reuse_within=settings.cg_tol)
            mean, variance = iterate.latent_mean[current], iterate.latent_variance[current]
            xi_new = np.sqrt(variance + mean**2)
            bound = 0.5 * (float(targets @ iterate.latent_mean) - iterate.log_det) + float(counts @ _bound_constant(xi))
            norm = float(np.linalg.norm(posterior.kernel.weight_mean(points, posterior.alpha())))
            run.record(xi, xi_new, bound, norm)
            return xi_new, -run.change

        (_squarem if accelerate else _plain_em)(em_map, xi_init, run)
        # The kept posterior: factored at exactly its weights (a rejected extrapolation: back to its
        # posterior) and solved to cg_tol, from the last solution.
        posterior.e_step(weights_at(run.posterior_xi))
        return posterior, run

    def spectral_basis(self, settings: SpectralSettings) -> SpectralBasis:
        """The hinge lattice's eigenbasis under ``settings`` (cached; ValueError when the hinges are no 2D lattice)."""
        if self._spectral_basis is None or self._spectral_basis.settings != settings:
            hinges = np.ascontiguousarray(self.hinge_points, dtype=np.float64)
            self._spectral_basis = _shared_spectral_basis(hinges.tobytes(), hinges.shape, self.gamma,
                                                          self.prior_variance, settings)
        return self._spectral_basis

    def _spectral_em(
        self,
        basis: SpectralBasis,
        merged: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        counts: np.ndarray,
        ones: np.ndarray,
        n_iter: int,
        tol: float | None,
        xi_init: np.ndarray,
        accelerate: bool,
    ) -> tuple[SpectralPosterior, "_EMRun"]:
        """The EM of :meth:`_em` in the reduced basis over all pseudo-observations.

        Each E-step factors the dense block of P = I / sigma + Psi^T W Psi at every pseudo-observation's
        weight (the earlier updates' fixed, this update's 2 n lambda(xi)) and solves m over every kept mode;
        the bound is :class:`SBHMUpdateResult`'s L with the previous posterior's log det P_prev and
        rhs_prev^T m_prev from one factorisation at the start, so it is the exact solvers' L up to the dropped
        modes and, with light modes, up to log det P's block-diagonal approximation.
        """
        points, base, targets, current = merged
        index = basis.lattice_index(points)
        assert index is not None
        before = targets.copy()
        before[current] -= ones - 0.5 * counts
        previous = SpectralPosterior(basis, self.prior_variance, index, before).e_step(base, moments=False)
        posterior = SpectralPosterior(basis, self.prior_variance, index, targets)
        run = _EMRun(n_iter, tol)
        factored_at: list[np.ndarray] = []  # the xi of the posterior's current factor

        def weights_at(xi: np.ndarray) -> np.ndarray:
            weights = base.copy()
            weights[current] += 2.0 * counts * jaakkola_lambda(xi)
            return weights

        def em_map(xi: np.ndarray) -> tuple[np.ndarray, float]:
            factored_at[:] = [xi]
            iterate = posterior.e_step(weights_at(xi))
            mean, variance = iterate.latent_mean[current], iterate.latent_variance[current]
            xi_new = np.sqrt(variance + mean**2)
            bound = 0.5 * (previous.log_det_precision - iterate.log_det_precision + iterate.rhs_dot_mean
                           - previous.rhs_dot_mean) + float(counts @ _bound_constant(xi))
            run.record(xi, xi_new, bound, float(np.linalg.norm(posterior.mean)))
            return xi_new, bound

        (_squarem if accelerate else _plain_em)(em_map, xi_init, run)
        if not np.array_equal(factored_at[0], run.posterior_xi):  # a rejected extrapolation: back to its posterior
            posterior.e_step(weights_at(run.posterior_xi))
        return posterior, run

    def spectral_posterior(self) -> SpectralPosterior | None:
        """The reduced posterior while the map holds one (rebuilt from the pseudo-observations after a load)."""
        if self.spectral is None:
            return None
        if self._spectral_posterior is None:
            assert self.data_points is not None
            basis = self.spectral_basis(self.spectral)
            index = basis.lattice_index(self.data_points)
            assert index is not None  # from_dict checked it
            self._spectral_posterior = SpectralPosterior(basis, self.prior_variance, index, self.data_targets)
            self._spectral_posterior.e_step(self.data_weights)
        return self._spectral_posterior

    @property
    def compact(self) -> bool:
        """True while the posterior is held without a d x d matrix (after a local or spectral update): its
        joint Monte-Carlo covariance would need the d x d factorisation these solvers avoid."""
        return self.local is not None or self.spectral is not None

    def prior_kernel(self) -> PriorKernel:
        """The latent prior kernel k(q, q') = sigma (1 + phi_rbf(q)^T phi_rbf(q')) of S_0 = sigma I."""
        return PriorKernel(self.hinge_points, self.gamma, self.prior_variance)

    def tiling_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the hinge points: the box the local solver's tiles cover."""
        return self.hinge_points.min(axis=0), self.hinge_points.max(axis=0)

    def local_posterior(self) -> LocalPosterior | None:
        """The windowed posterior while the map holds one (rebuilt from the pseudo-observations after a load)."""
        if self.local is None:
            return None
        if self._local_posterior is None:
            assert self.data_points is not None
            self._local_posterior = LocalPosterior(self.prior_kernel(), self.data_points, self.data_targets,
                                                   self.local, self.tiling_bounds())
            self._local_posterior.e_step(self.data_weights, self._local_solution)
        return self._local_posterior

    def _remembered_xi(self, points: np.ndarray) -> np.ndarray:
        """xi of the previous update at each of ``points`` (exact coordinate match), 0 elsewhere."""
        memory = {row.tobytes(): value for row, value in zip(self.xi_points, self.xi_values)}
        return np.array([memory.get(row.tobytes(), 0.0) for row in points])

    def _em(
        self,
        phi: np.ndarray,
        counts: np.ndarray,
        ones: np.ndarray,
        n_iter: int,
        tol: float | None,
        xi_init: np.ndarray,
        accelerate: bool,
        data_space: bool,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, "_EMRun"]:
        prior_precision = self.precision
        rhs = prior_precision @ self.mean + phi.T @ (ones - 0.5 * counts)
        xi_step = self._xi_in_data_space(phi, rhs) if data_space else self._xi_in_weight_space(phi, rhs)
        prior_quadratic = float(self.mean @ prior_precision @ self.mean)
        run = _EMRun(n_iter, tol)

        def em_map(xi: np.ndarray) -> tuple[np.ndarray, float]:
            """One E+M step from xi: (the new xi, L(xi) of the E-step posterior built from xi)."""
            iterate = xi_step(2.0 * counts * jaakkola_lambda(xi))
            bound = 0.5 * (iterate.log_det_ratio + iterate.rhs_dot_mean - prior_quadratic) + float(counts @ _bound_constant(xi))
            run.record(xi, iterate.xi, bound, iterate.mean_norm)
            return iterate.xi, bound

        (_squarem if accelerate else _plain_em)(em_map, xi_init, run)
        # The posterior is the last E-step's, i.e. the one built from the xi the last M-step started from.
        mean, precision, chol = self._posterior(phi, rhs, 2.0 * counts * jaakkola_lambda(run.posterior_xi))
        return mean, precision, chol, run

    def _posterior(
        self, phi: np.ndarray, rhs: np.ndarray, weights: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """E-step: P = P_prior + Phi^T diag(weights) Phi, m = P^-1 rhs (Cholesky, no inverse)."""
        scaled = phi * np.sqrt(weights)[:, None]
        precision_lower = blas.dsyrk(1.0, scaled, beta=1.0, c=self.precision, trans=1, lower=1)
        chol = _lower_cholesky(precision_lower)
        mean = cho_solve((chol, True), rhs, check_finite=False)
        precision = np.tril(precision_lower) + np.tril(precision_lower, -1).T
        return mean, precision, chol

    def _xi_in_weight_space(self, phi: np.ndarray, rhs: np.ndarray) -> Callable[[np.ndarray], _EMIterate]:
        """One E+M step in the d-dimensional weight space: xi^2 = ||L^-1 phi||^2 + (phi^T m)^2, and
        log |S| / |S_0| = 2 sum log diag L_0 - 2 sum log diag L."""
        prior_log_det = 2.0 * float(np.sum(np.log(np.diag(self.cholesky_factor()))))

        def step(weights: np.ndarray) -> _EMIterate:
            mean, _, chol = self._posterior(phi, rhs, weights)
            projected = solve_triangular(chol, phi.T, lower=True, check_finite=False)
            xi = np.sqrt(np.einsum("ij,ij->j", projected, projected) + (phi @ mean) ** 2)
            log_det_ratio = prior_log_det - 2.0 * float(np.sum(np.log(np.diag(chol))))
            return _EMIterate(xi, log_det_ratio, float(rhs @ mean), float(np.linalg.norm(mean)))

        return step

    def _xi_in_data_space(self, phi: np.ndarray, rhs: np.ndarray) -> Callable[[np.ndarray], _EMIterate]:
        """The same E+M step in the u-dimensional data space (u distinct points < d), by Woodbury.

        With the prior covariance S_0 = (L_0 L_0^T)^-1, K = Phi S_0 Phi^T, k = Phi S_0 rhs, W = diag(w) and
        M = I + W^1/2 K W^1/2 = L_M L_M^T, the E-step posterior S = (S_0^-1 + Phi^T W Phi)^-1 gives

            Phi S Phi^T = K - K W^1/2 M^-1 W^1/2 K,   Phi m = k - K W^1/2 M^-1 W^1/2 k.

        Since K W^1/2 = W^-1/2 (M - I), both collapse to (w > 0 always: lambda > 0)

            (Phi S Phi^T)_ii = (1 - (M^-1)_ii) / w_i,   (Phi m)_i = (M^-1 W^1/2 k)_i / sqrt(w_i),

        so an iteration needs only L_M (u^3 / 3) and L_M^-1 (u^3 / 3, for diag M^-1): (2/3) u^3 instead of
        2 u d^2 + d^3 / 3 in weight space. K and k are computed once. For the bound:
        log |S| / |S_0| = -2 sum log diag L_M, rhs^T m = rhs^T S_0 rhs - z^T M^-1 z (z = W^1/2 k) and
        m = S_0 (rhs - Phi^T W^1/2 M^-1 z) (two triangular solves with L_0: O(d^2)).
        """
        whiten, unwhiten = self._prior_whitening()
        b = whiten(phi.T)
        kernel = b.T @ b
        whitened_rhs = whiten(rhs)
        k_rhs = b.T @ whitened_rhs
        rhs_prior_rhs = float(whitened_rhs @ whitened_rhs)
        identity = np.eye(phi.shape[0])

        def step(weights: np.ndarray) -> _EMIterate:
            root = np.sqrt(weights)
            chol = cholesky(identity + root[:, None] * kernel * root[None, :], lower=True, check_finite=False)
            inverse_chol, info = lapack.dtrtri(chol, lower=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"dtrtri failed (info {info})")
            diag_inverse = np.einsum("ij,ij->j", inverse_chol, inverse_chol)
            z = root * k_rhs
            solved = cho_solve((chol, True), z, check_finite=False)  # M^-1 z
            variance = np.maximum((1.0 - diag_inverse) / weights, 0.0)
            xi = np.sqrt(variance + (solved / root) ** 2)
            mean = unwhiten(whiten(rhs - phi.T @ (root * solved)))
            return _EMIterate(xi, -2.0 * float(np.sum(np.log(np.diag(chol)))), rhs_prior_rhs - float(z @ solved),
                              float(np.linalg.norm(mean)))

        return step

    def _prior_whitening(self) -> tuple[Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], np.ndarray]]:
        """x -> L_0^-1 x and x -> L_0^-T x for the current prior's Cholesky factor L_0 (S_0^-1 = L_0 L_0^T); a
        scaling by sqrt(sigma) while the map still holds its initial prior S_0 = sigma I (the first update)."""
        if self._initial_prior:
            root = np.sqrt(self.prior_variance)
            return (lambda x: x * root), (lambda x: x * root)
        chol = self.cholesky_factor()
        return (lambda x: solve_triangular(chol, x, lower=True, check_finite=False),
                lambda x: solve_triangular(chol, x, lower=True, trans="T", check_finite=False))

    # ------------------------------------------------------------------ prediction
    def covariance(self) -> np.ndarray:
        """S = (S^-1)^-1, computed on demand from the Cholesky factor of the precision."""
        return cho_solve((self.cholesky_factor(), True), np.eye(self.dim), check_finite=False)

    def latent_moments(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean m^T phi and variance s2 = phi^T S phi of the latent a = w^T phi at each point (after a local
        update: the windowed moments, :meth:`LocalPosterior.moments`)."""
        windowed = self.local_posterior()
        if windowed is not None:
            return windowed.moments(self._check_points(points))
        reduced = self.spectral_posterior()
        if reduced is not None:
            return reduced.moments(self._check_points(points))
        if self._initial_prior:
            pts = self._check_points(points)
            return np.zeros(len(pts)), self._prior_covariance(pts, None)
        phi = self.features(points)
        projected = solve_triangular(self.cholesky_factor(), phi.T, lower=True, check_finite=False)
        return phi @ self.mean, np.einsum("ij,ij->j", projected, projected)

    def _prior_covariance(self, points: np.ndarray, point: np.ndarray | None) -> np.ndarray:
        """Under the initial prior w ~ N(0, sigma I): Var a(q) = sigma + k_g(q, q) (``point`` None), else
        Cov(a(q), a(point)) = sigma + k_g(q, point), from the prior kernel (per lattice axis on a lattice)
        without the d x d factor."""
        kernel = self.prior_kernel()
        if point is None:
            return self.prior_variance + kernel.diagonal(points)
        return self.prior_variance + kernel(points, point[None, :])[:, 0]

    def predict_mean(self, points: np.ndarray) -> np.ndarray:
        """Probit-approximated p(y = 1 | q, m, S) = sigmoid(m^T phi / sqrt(1 + pi s2 / 8)).

        Args:
            points: (n, D) float64, metres.

        Returns:
            (n,) float64 in (0, 1).
        """
        mu_a, s2 = self.latent_moments(points)
        return sigmoid(mu_a / np.sqrt(1.0 + np.pi * s2 / 8.0))

    def predict_std(self, points: np.ndarray) -> np.ndarray:
        """Exact marginal std of f = sigmoid(a) at each point, a = w^T phi ~ N(m^T phi, phi^T S phi).

        Var f = E[sigmoid(a)^2] - E[sigmoid(a)]^2, each expectation by quadrature
        (:func:`sigmoid_gaussian_expectations`, accurate for any latent variance). No sampling, so a map
        that has seen nothing shows its prior spread (about 0.5 everywhere under the wide prior) and no
        Monte-Carlo texture. The diagonal of :meth:`predict`'s Sigma_f estimates the same quantity from
        samples.

        Args:
            points: (n, D) float64, metres.

        Returns:
            (n,) float64 in [0, 0.5].
        """
        mu_a, s2 = self.latent_moments(points)
        return np.sqrt(sigmoid_gaussian_moments(mu_a, s2)[1])

    def predictive_moments(self, points: np.ndarray) -> PredictiveMoments:
        """The deterministic moments behind every acquisition function (issue 21; no sampling).

        mu is the probit mean of :meth:`predict_mean`, variance the exact marginal of :meth:`predict_std`,
        and difference_variance Var[f(q) - f(q+)] for nEI, from the exact latent cross-covariance
        Phi S phi(q+) and a fixed quasi-Monte-Carlo rule (:func:`sigmoid_gaussian_difference_variance`). The same map gives
        bit-identical moments, so the same data gives the same q* whatever generator the loop holds. After a
        local update every moment is the windowed one and the cross-covariance with q+ comes from q+'s window
        (:meth:`LocalPosterior.covariance_with`); after a spectral update all come from the reduced posterior
        (:class:`~bro_console.core.sbhm_spectral.SpectralPosterior`): no d x d matrix is formed.

        Args:
            points: (n, D) float64, metres.
        """
        windowed = self.local_posterior()
        reduced = self.spectral_posterior()
        pts = self._check_points(points)
        if windowed is not None:
            latent_mean, latent_variance = windowed.moments(pts)
        elif reduced is not None:
            latent_mean, latent_variance = reduced.moments(pts)
        elif self._initial_prior:
            latent_mean, latent_variance = np.zeros(len(pts)), self._prior_covariance(pts, None)
        else:
            phi = self._features(pts)
            projected = solve_triangular(self.cholesky_factor(), phi.T, lower=True, check_finite=False)
            latent_mean = phi @ self.mean
            latent_variance = np.einsum("ij,ij->j", projected, projected)
        mu = sigmoid(latent_mean / np.sqrt(1.0 + np.pi * latent_variance / 8.0))
        variance = sigmoid_gaussian_moments(latent_mean, latent_variance)[1]
        best = int(np.argmax(mu))
        if windowed is not None or reduced is not None:
            cross = (windowed or reduced).covariance_with(pts, pts[best])  # type: ignore[union-attr]
            cross[best] = latent_variance[best]
        elif self._initial_prior:
            cross = self._prior_covariance(pts, pts[best])
            cross[best] = latent_variance[best]
        else:
            cross = projected.T @ projected[:, best]
        return PredictiveMoments(mu, variance, best,
                                 lambda: sigmoid_gaussian_difference_variance(latent_mean, latent_variance, cross, best),
                                 latent_mean, latent_variance)

    def predict(
        self, points: np.ndarray, n_samples: int = 500, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of f(w) = [p(y=1 | q_1, w), ..., p(y=1 | q_n, w)] (SPEC section 2).

        mu_f is the probit approximation of :meth:`predict_mean`; Sigma_f is the sample covariance of f
        over ``n_samples`` draws w = m + L^-T z, z ~ N(0, I), L the Cholesky factor of the precision. This is
        the joint quantity: after a local update it factors the exact d x d precision built from the
        pseudo-observations (O(d^3)); after a spectral update the draws are of the d' reduced weights
        (w' = m' + L'^-T z, f = sigmoid(Psi w')). The loop records the marginal variances instead for both.

        Args:
            points: (n, D) float64, metres.
            n_samples: Monte-Carlo draws (>= 2).
            rng: random generator (default ``np.random.default_rng(0)``, so results are reproducible).

        Returns:
            mu_f: (n,) float64; Sigma_f: (n, n) float64 symmetric.
        """
        if n_samples < 2:
            raise ValueError(f"n_samples must be at least 2, got {n_samples}")
        rng = np.random.default_rng(0) if rng is None else rng
        reduced = self.spectral_posterior()
        if reduced is not None:
            psi = reduced.basis.features(self._check_points(points))
            f = sigmoid(psi @ reduced.sample_weights(rng.standard_normal((reduced.basis.dim, n_samples))))
            return self.predict_mean(points), np.cov(f)
        phi = self.features(points)
        z = rng.standard_normal((self.dim, n_samples))
        weights = self.mean[:, None] + solve_triangular(
            self.cholesky_factor(), z, lower=True, trans="T", check_finite=False
        )
        f = sigmoid(phi @ weights)
        return self.predict_mean(points), np.cov(f)

    # ------------------------------------------------------------------ persistence
    def _initial_prior_state(self, state: dict[str, np.ndarray | float | int]) -> bool:
        """Whether ``state`` holds this map's initial prior (mean 0, precision I / sigma) as (mean, precision)."""
        return all(k in state for k in _DENSE_KEYS) and bool(
            np.array_equal(np.asarray(state["mean"]), np.zeros(self.dim))
            and np.array_equal(np.asarray(state["precision"]), np.eye(self.dim) / self.prior_variance))

    def to_dict(self) -> dict[str, np.ndarray | float | int]:
        """State as plain arrays and numbers (for ``np.savez`` or the session store); exact round trip.

        The pseudo-observations whenever the map has them; ``mean`` and ``precision`` when the map holds
        them (not after a local or spectral update, whose ``local_*`` or ``spectral_tol`` entries say so, nor
        before the dense posterior was first needed); at least one of the two.
        """
        state: dict[str, np.ndarray | float | int] = {
            "hinge_points": self.hinge_points.copy(),
            "gamma": self.gamma,
            "prior_variance": self.prior_variance,
            "n_updates": self.n_updates,
            "xi_points": self.xi_points.copy(),
            "xi_values": self.xi_values.copy(),
        }
        if self.local is not None:
            windowed = self.local_posterior()
            assert windowed is not None
            state.update(local_tile_m=self.local.tile_m, local_halo_m=self.local.halo_m,
                         local_alpha=windowed.alpha_rbf.copy(), local_alpha_one=windowed.alpha_one.copy())
        elif self.spectral is not None:
            state.update(spectral_tol=self.spectral.tol)
            if self.spectral.covariance_tol is not None:
                state.update(spectral_covariance_tol=self.spectral.covariance_tol)
        elif self._precision is not None or self.data_points is None:
            state.update(mean=self.mean.copy(), precision=self.precision.copy())
        if self.data_points is not None:
            state.update(data_points=self.data_points.copy(), data_weights=self.data_weights.copy(),
                         data_targets=self.data_targets.copy())
        return state

    @classmethod
    def from_dict(cls, state: dict[str, np.ndarray | float | int]) -> "SBHM":
        """Rebuild a map saved with :meth:`to_dict` (bit-for-bit the same state)."""
        has_data, has_dense = all(k in state for k in _DATA_KEYS), all(k in state for k in _DENSE_KEYS)
        missing = [k for k in ("hinge_points", "gamma", "prior_variance") if k not in state]
        if missing or not (has_data or has_dense):
            raise ValueError(f"SBHM state is missing keys: {missing or list(_DENSE_KEYS)}")
        sbhm = cls(np.asarray(state["hinge_points"]), float(state["gamma"]), float(state["prior_variance"]))
        if has_data:
            points = np.array(state["data_points"], dtype=np.float64).reshape(-1, sbhm.hinge_points.shape[1])
            weights = np.array(state["data_weights"], dtype=np.float64).reshape(-1)
            targets = np.array(state["data_targets"], dtype=np.float64).reshape(-1)
            if not (len(points) == len(weights) == len(targets)) or np.any(weights < 0):
                raise ValueError("SBHM state has pseudo-observations of different lengths or negative weights")
            sbhm.data_points, sbhm.data_weights, sbhm.data_targets = points, weights, targets
            sbhm._initial_prior = len(points) == 0
        elif not sbhm._initial_prior_state(state):
            sbhm.data_points = None  # saved before issue 25: the posterior is known only as (mean, precision)
        if "local_tile_m" in state and has_data:
            sbhm.local = LocalSettings(float(state["local_tile_m"]), float(state["local_halo_m"]))
            if "local_alpha" in state and "local_alpha_one" in state:
                sbhm._local_solution = (np.array(state["local_alpha"], dtype=np.float64).reshape(-1),
                                        np.array(state["local_alpha_one"], dtype=np.float64).reshape(-1))
        elif "spectral_tol" in state and has_data:
            covariance_tol = state.get("spectral_covariance_tol")  # absent: one dense block (and before it existed)
            sbhm.spectral = SpectralSettings(float(state["spectral_tol"]),
                                             None if covariance_tol is None else float(covariance_tol))
            assert sbhm.data_points is not None
            if sbhm.spectral_basis(sbhm.spectral).lattice_index(sbhm.data_points) is None:
                raise ValueError("SBHM state: a spectral map's pseudo-observations are not on its hinge lattice")
        elif has_dense:
            mean = np.array(state["mean"], dtype=np.float64)
            precision = np.array(state["precision"], dtype=np.float64)
            if mean.shape != (sbhm.dim,) or precision.shape != (sbhm.dim, sbhm.dim):
                raise ValueError(
                    f"SBHM state has mean {mean.shape} / precision {precision.shape}, expected ({sbhm.dim},)"
                )
            sbhm._initial_prior = sbhm._initial_prior_state(state)
            sbhm._mean, sbhm._precision = mean, precision
        sbhm.n_updates = int(state.get("n_updates", 0))
        if "xi_points" in state:
            sbhm.xi_points = np.array(state["xi_points"], dtype=np.float64).reshape(-1, sbhm.hinge_points.shape[1])
            sbhm.xi_values = np.array(state["xi_values"], dtype=np.float64).reshape(-1)
        return sbhm
