"""Acquisition functions of Bayesian Retraction Optimization (paper Sec. BRO and Appendix).

All functions take the SBHM's predictive distribution over the query grid, f ~ N(mu_f, Sigma_f)
(``mu``: (N,), ``cov``: (N, N)), and return one value per query point. With q+ = argmax_j mu_j and
mu+ = mu_{q+}:

    EI(q)  = (mu(q) - mu+ - eps) Phi(z) + sigma(q) psi(z),        z = (mu(q) - mu+ - eps) / sigma(q),
             sigma(q) = sqrt(Sigma_f(q, q))                               (Jones et al. 1998)
    nEI(q) = the same with sigma_hat(q) = sqrt(Sigma_f(q,q) + Sigma_f(q+,q+) - 2 Sigma_f(q,q+))
                                                                          (Zhou et al. 2024)
    UCB(q) = mu(q) + eps sigma(q)                                         (Srinivas et al. 2009)
    BALD(q) = I(y; w | q), the expected information gain about the map    (Houlsby et al. 2011)

Phi and psi are the standard normal CDF and PDF. As sigma -> 0, EI -> max(mu - mu+ - eps, 0); the helper
:func:`expected_improvement_from_moments` implements that limit and a cancellation-free form
EI = sigma h(z), h(z) = psi(z) + z Phi(z). Because the paper's eps = 1 pushes z far into the left tail,
the acquisition point is chosen on log EI (:func:`log_expected_improvement_from_moments`), which has the
same argmax but does not underflow to a tie of zeros.

"bald" (not in the paper, issue 7) is computed in :mod:`bro_console.core.information`; it has no eps.

Every function is evaluated on :class:`~bro_console.core.sbhm.PredictiveMoments` (issue 21): sigma(q)^2 is
its ``variance``, sigma_hat(q)^2 its ``difference_variance`` and BALD uses its latent moments. From
``SBHM.predictive_moments`` all of them are exact marginals (quadrature, no sampling), so the same data
gives the same q* whatever generator is passed; only "random" draws from it. The (mu, cov) functions
read the same moments off a covariance matrix (:meth:`PredictiveMoments.from_covariance`): BALD then uses
``samples`` (S, N) when given, else a Beta moment match of (mu, diag cov).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.special import erfcx, ndtr

from bro_console.core.information import bald_from_latent, bald_from_moments, bald_from_samples
from bro_console.core.sbhm import PredictiveMoments

_SQRT_HALF_PI = np.sqrt(np.pi / 2.0)
_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)


def _check_moments(mu: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mu = np.asarray(mu, dtype=np.float64)
    cov = np.asarray(cov, dtype=np.float64)
    if mu.ndim != 1 or mu.shape[0] == 0:
        raise ValueError(f"mu must have shape (N,) with N >= 1, got {mu.shape}")
    if cov.shape != (mu.shape[0], mu.shape[0]):
        raise ValueError(f"cov must have shape ({mu.shape[0]}, {mu.shape[0]}), got {cov.shape}")
    if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(cov))):
        raise ValueError("mu and cov must be finite")
    return mu, cov


def _std(variance: np.ndarray) -> np.ndarray:
    # Monte-Carlo covariances can give tiny negative variances; they are zero.
    return np.sqrt(np.maximum(variance, 0.0))


def _h(z: np.ndarray) -> np.ndarray:
    """h(z) = psi(z) + z Phi(z) >= 0, written as psi(z) (1 + z R(z)) with the Mills ratio for z < 0."""
    z = np.asarray(z, dtype=np.float64)
    psi = np.exp(-0.5 * z**2 - _LOG_SQRT_2PI)
    negative = z < 0
    z_neg = np.where(negative, z, 0.0)
    mills = _SQRT_HALF_PI * erfcx(-z_neg / np.sqrt(2.0))  # Phi(z) / psi(z), finite for z <= 0
    return np.where(negative, psi * (1.0 + z_neg * mills), psi + np.where(negative, 0.0, z) * ndtr(z))


def expected_improvement_from_moments(improvement: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """EI = improvement Phi(z) + sigma psi(z), z = improvement / sigma; limit max(improvement, 0) at sigma = 0.

    Args:
        improvement: (N,) mu(q) - mu+ - eps.
        sigma: (N,) >= 0 predictive standard deviation.
    """
    improvement = np.asarray(improvement, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    positive = sigma > 0
    safe_sigma = np.where(positive, sigma, 1.0)
    return np.where(positive, safe_sigma * _h(improvement / safe_sigma), np.maximum(improvement, 0.0))


def log_expected_improvement_from_moments(improvement: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """log EI, finite wherever EI > 0 even when EI underflows (-inf where EI is exactly 0).

    log EI = log sigma + log h(z); for z < -1, log h(z) = log psi(z) + log1p(z R(z)), R the Mills ratio;
    otherwise log h(z) directly.
    """
    improvement = np.asarray(improvement, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    positive = sigma > 0
    safe_sigma = np.where(positive, sigma, 1.0)
    z = improvement / safe_sigma
    tail = z < -1.0
    far = z < -1e4
    z_tail = np.where(tail & ~far, z, -2.0)
    log_tail = (
        -0.5 * z_tail**2 - _LOG_SQRT_2PI + np.log1p(z_tail * _SQRT_HALF_PI * erfcx(-z_tail / np.sqrt(2.0)))
    )
    # Beyond z = -1e4, 1 + z R(z) = 1/z^2 - 3/z^4 + ... cancels to rounding: use the asymptotic series.
    z_far = np.where(far, z, -2e4)
    log_far = -0.5 * z_far**2 - _LOG_SQRT_2PI - 2.0 * np.log(-z_far) + np.log1p(-3.0 / z_far**2)
    log_tail = np.where(far, log_far, log_tail)
    with np.errstate(divide="ignore"):
        log_body = np.log(_h(np.where(tail, 0.0, z)))
        log_zero_sigma = np.log(np.maximum(improvement, 0.0))
    return np.where(positive, np.log(safe_sigma) + np.where(tail, log_tail, log_body), log_zero_sigma)


def expected_improvement(mu: np.ndarray, cov: np.ndarray, eps: float = 1.0) -> np.ndarray:
    """EI(q) over the query grid with sigma(q) = sqrt(Sigma_f(q, q)) (paper Appendix).

    Args:
        mu: (N,) predictive mean mu_f.
        cov: (N, N) predictive covariance Sigma_f.
        eps: exploration margin (paper: 1.0).

    Returns:
        (N,) EI values, >= 0.
    """
    mu, cov = _check_moments(mu, cov)
    return expected_improvement_from_moments(mu - mu.max() - eps, _std(np.diag(cov)))


def noisy_sigma(cov: np.ndarray, best_index: int) -> np.ndarray:
    """sigma_hat(q) = sqrt(Sigma_f(q,q) + Sigma_f(q+,q+) - 2 Sigma_f(q,q+)): std of f(q) - f(q+)."""
    diag = np.diag(cov)
    return _std(diag + diag[best_index] - 2.0 * cov[:, best_index])


def noisy_expected_improvement(mu: np.ndarray, cov: np.ndarray, eps: float = 1.0) -> np.ndarray:
    """nEI(q): EI with sigma_hat(q), the std of f(q) - f(q+) (paper Appendix; zero at q = q+ by design).

    Args:
        mu: (N,) predictive mean mu_f.
        cov: (N, N) predictive covariance Sigma_f.
        eps: exploration margin (paper: 1.0).
    """
    mu, cov = _check_moments(mu, cov)
    best = int(np.argmax(mu))
    return expected_improvement_from_moments(mu - mu[best] - eps, noisy_sigma(cov, best))


def upper_confidence_bound(mu: np.ndarray, cov: np.ndarray, eps: float = 2.0) -> np.ndarray:
    """UCB(q) = mu(q) + eps sigma(q) (paper Appendix; paper eps = 2.0)."""
    mu, cov = _check_moments(mu, cov)
    return mu + eps * _std(np.diag(cov))


def information_gain(mu: np.ndarray, cov: np.ndarray, samples: np.ndarray | None = None) -> np.ndarray:
    """BALD(q) = I(y; w | q) in nats: from ``samples`` (S, N) when given, else from (mu, diag cov).

    Args:
        mu: (N,) predictive mean mu_f; cov: (N, N) predictive covariance Sigma_f.
        samples: optional (S, N) Monte-Carlo draws of f (``information.posterior_samples``).
    """
    mu, cov = _check_moments(mu, cov)
    return _information_gain(PredictiveMoments.from_covariance(mu, cov), samples)


def _information_gain(moments: PredictiveMoments, samples: np.ndarray | None) -> np.ndarray:
    """Exact BALD from the latent moments when present, else from ``samples``, else the Beta match."""
    if samples is not None:
        samples = np.asarray(samples, dtype=np.float64)
        if samples.ndim != 2 or samples.shape[1] != moments.mu.shape[0]:
            raise ValueError(f"samples must have shape (n_samples, {moments.mu.shape[0]}), got {samples.shape}")
        return bald_from_samples(samples)
    if moments.latent_mean is not None and moments.latent_variance is not None:
        return bald_from_latent(moments.latent_mean, moments.latent_variance)
    return bald_from_moments(np.clip(moments.mu, 0.0, 1.0), moments.variance)


Scores = Callable[[PredictiveMoments, float, "np.ndarray | None"], np.ndarray]
"""(moments, eps, samples) -> (N,) values; eps is ignored by functions without one, samples by all but BALD."""


def _ei_values(noisy: bool, log: bool) -> Scores:
    def scores(moments: PredictiveMoments, eps: float, samples: np.ndarray | None) -> np.ndarray:
        mu = moments.mu
        if noisy and not (moments.difference_variance.shape == mu.shape
                          and np.all(np.isfinite(moments.difference_variance))):
            raise ValueError("moments.difference_variance must be a finite (N,) array")
        sigma = _std(moments.difference_variance if noisy else moments.variance)
        improvement = mu - mu[moments.best_index] - eps
        if log:
            return log_expected_improvement_from_moments(improvement, sigma)
        return expected_improvement_from_moments(improvement, sigma)

    return scores


def _ucb_values(moments: PredictiveMoments, eps: float, samples: np.ndarray | None) -> np.ndarray:
    return moments.mu + eps * _std(moments.variance)


def _bald_values(moments: PredictiveMoments, eps: float, samples: np.ndarray | None) -> np.ndarray:
    return _information_gain(moments, samples)


@dataclass(frozen=True)
class AcquisitionSpec:
    """One acquisition function, everything every part of the package needs to know about it.

    Attributes:
        name: the name used in settings, the CLI, the store and the study ("ei", ...).
        label: how people read it ("EI", "noisy EI", ...).
        default_eps: the paper's eps (EI 1.0, nEI 1.0, UCB 2.0); None for functions without one.
        values: (moments, eps, samples) -> the function's value on the grid (what the console draws).
        ranking: (moments, eps, samples) -> the score q* maximises (log EI for EI and nEI: the same
            argmax without underflow); None for the random baseline (q* uniform over the grid).
        in_paper: whether the paper evaluates it (BALD is our addition).
        colour: matplotlib colour of its curves in the study's figures.
    """

    name: str
    label: str
    default_eps: float | None
    values: Scores
    ranking: Scores | None
    in_paper: bool
    colour: str

    def eps_or_default(self, eps: float | None) -> float:
        """``eps`` if given, else the paper's; 0.0 for functions without one."""
        if eps is not None:
            return float(eps)
        return 0.0 if self.default_eps is None else self.default_eps


def _zeros(moments: PredictiveMoments, eps: float, samples: np.ndarray | None) -> np.ndarray:
    return np.zeros_like(moments.mu)


ACQUISITIONS: dict[str, AcquisitionSpec] = {
    spec.name: spec
    for spec in (
        AcquisitionSpec("ei", "EI", 1.0, _ei_values(noisy=False, log=False), _ei_values(noisy=False, log=True),
                        True, "tab:blue"),
        AcquisitionSpec("nei", "noisy EI", 1.0, _ei_values(noisy=True, log=False), _ei_values(noisy=True, log=True),
                        True, "tab:orange"),
        AcquisitionSpec("ucb", "UCB", 2.0, _ucb_values, _ucb_values, True, "tab:green"),
        AcquisitionSpec("random", "random (no acquisition)", None, _zeros, None, True, "tab:gray"),
        AcquisitionSpec("bald", "BALD (information gain)", None, _bald_values, _bald_values, False, "tab:red"),
    )
}
"""The acquisition registry: the one place an acquisition function is named and described."""

ACQUISITION_FUNCTIONS: tuple[str, ...] = tuple(ACQUISITIONS)
PAPER_ACQUISITIONS: tuple[str, ...] = tuple(name for name, spec in ACQUISITIONS.items() if spec.in_paper)


def acquisition_spec(name: str) -> AcquisitionSpec:
    """The registry entry of ``name``; ValueError naming the known ones otherwise."""
    if name not in ACQUISITIONS:
        raise ValueError(f"acquisition must be one of {ACQUISITION_FUNCTIONS}, got {name!r}")
    return ACQUISITIONS[name]


def acquisition_values(
    name: str, mu: np.ndarray, cov: np.ndarray, eps: float | None = None, samples: np.ndarray | None = None
) -> np.ndarray:
    """The named acquisition function on the grid from (mu, Sigma_f): EI, nEI, UCB or BALD values (zeros
    for "random"). ``samples`` (S, N), optional, is used by "bald" only (see :func:`information_gain`).
    The loop uses :func:`acquisition_values_from_moments` with the map's exact moments.
    """
    mu, cov = _check_moments(mu, cov)
    return acquisition_values_from_moments(name, PredictiveMoments.from_covariance(mu, cov), eps, samples)


def acquisition_values_from_moments(name: str, moments: PredictiveMoments, eps: float | None = None,
                                    samples: np.ndarray | None = None) -> np.ndarray:
    """The named acquisition function on the grid from predictive moments (``SBHM.predictive_moments``)."""
    spec = acquisition_spec(name)
    return spec.values(_checked(moments), spec.eps_or_default(eps), samples)


def _checked(moments: PredictiveMoments) -> PredictiveMoments:
    n = moments.mu.shape[0] if moments.mu.ndim == 1 else 0
    if n == 0:
        raise ValueError(f"moments.mu must have shape (N,) with N >= 1, got {moments.mu.shape}")
    arrays = [moments.mu, moments.variance]  # nEI's difference variance is checked where it is read
    if any(a.shape != (n,) for a in arrays) or not 0 <= moments.best_index < n:
        raise ValueError(f"moments must hold (N,) = ({n},) arrays and a best_index in [0, {n})")
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise ValueError("moments must be finite")
    return moments


def select_acquisition_point(
    name: str,
    mu: np.ndarray,
    cov: np.ndarray,
    rng: np.random.Generator,
    eps: float | None = None,
    allowed: np.ndarray | None = None,
    samples: np.ndarray | None = None,
) -> int:
    """Index of q* = argmax of the named acquisition function from (mu, Sigma_f); see
    :func:`select_acquisition_point_from_moments` (the loop's path, with the map's exact moments).

    Args:
        name: a registry name (:data:`ACQUISITION_FUNCTIONS`).
        mu: (N,) predictive mean; cov: (N, N) predictive covariance.
        rng, eps, allowed: as in :func:`select_acquisition_point_from_moments`.
        samples: optional (S, N) Monte-Carlo draws of f, used by "bald" only (else its moment form).
    """
    mu, cov = _check_moments(mu, cov)
    return select_acquisition_point_from_moments(name, PredictiveMoments.from_covariance(mu, cov), rng, eps,
                                                 allowed, samples)


def select_acquisition_point_from_moments(
    name: str,
    moments: PredictiveMoments,
    rng: np.random.Generator,
    eps: float | None = None,
    allowed: np.ndarray | None = None,
    samples: np.ndarray | None = None,
) -> int:
    """Index of q* = argmax over the grid of the named acquisition function (exhaustive search).

    "random" is the paper's no-acquisition baseline: q* uniform over the (allowed) grid; it is the only
    function that draws from ``rng``. EI and nEI are ranked on log EI (same argmax, no underflow); if the
    ranking score is nowhere finite (EI exactly zero everywhere: all sigma = 0 and no improvement) the
    highest mu breaks the tie. Ties resolve to the lowest index.

    Args:
        name: a registry name (:data:`ACQUISITION_FUNCTIONS`).
        moments: predictive moments over the N query points (``SBHM.predictive_moments``).
        rng: random generator (used only by "random").
        eps: exploration parameter; default the paper's (EI 1.0, nEI 1.0, UCB 2.0).
        allowed: optional (N,) bool mask of eligible query points.
        samples: optional (S, N) Monte-Carlo draws of f, used by "bald" only.
    """
    spec = acquisition_spec(name)
    moments = _checked(moments)
    mask = np.ones(moments.mu.shape[0], dtype=bool) if allowed is None else np.asarray(allowed, dtype=bool)
    if mask.shape != moments.mu.shape or not mask.any():
        raise ValueError(f"allowed must be a (N,) bool mask with at least one True, got shape {mask.shape}")
    candidates = np.flatnonzero(mask)
    if spec.ranking is None:
        return int(rng.choice(candidates))
    scores = spec.ranking(moments, spec.eps_or_default(eps), samples)[candidates]
    if not np.isfinite(scores).any():
        scores = moments.mu[candidates]
    return int(candidates[int(np.argmax(scores))])
