"""Expected information gain about the attachment map (BALD; Houlsby et al. 2011, "Bayesian Active
Learning for Classification and Preference Learning").

The paper motivates BRO as maximising information gain but scores q with EI / UCB. This module gives the
information gain itself: the mutual information between the label y at a query point q and the SBHM's
weights w,

    I(y; w | q) = H[ E_w p(y=1 | q, w) ] - E_w H[ p(y=1 | q, w) ],     H[p] = -p ln p - (1-p) ln(1-p),

in nats, >= 0. It is large where the map is uncertain *because the weights are* (epistemic), and small
both where the map is confident and where every weight sample agrees on p = 0.5 (aleatoric noise).

Three estimators:

* :func:`bald_from_latent` -- exact (to quadrature) from the latent marginal a(q) ~ N(m^T phi, phi^T S phi):
  both terms are one-dimensional expectations over a(q), computed by quadrature. No
  sampling: the loop ranks BALD by this one (issue 21).

* :func:`bald_from_samples` -- the Monte-Carlo estimate from S posterior draws f_s = sigmoid(Phi w_s),
  w_s ~ N(m, S) (:func:`posterior_samples` draws exactly the w_s that ``SBHM.predict`` draws from the
  same generator state, so it reuses the Monte-Carlo draws behind Sigma_f).
* :func:`bald_from_moments` -- a closed form from the first two moments of f(q) alone, for callers that
  only hold (mu_f, Sigma_f), like the dissection loop's acquisition step: f(q) in (0, 1) is moment-matched
  by a Beta(a, b) with a + b = nu = mu (1 - mu) / v - 1, a = mu nu, and for that Beta

      E[H(f)] = psi(nu + 1) - ( a psi(a + 1) + b psi(b + 1) ) / nu        (psi the digamma function),

  so I ~= H(mu) - E[H(f)]. v -> 0 gives I -> 0; v -> mu (1 - mu) (f concentrated on {0, 1}) gives H(mu).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_triangular
from scipy.special import digamma, xlogy

from bro_console.core.sbhm import SBHM, sigmoid, sigmoid_gaussian_expectations

_MAX_CONCENTRATION = 1e12  # beyond this a Beta is a point mass to double precision: I = 0


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """H[p] = -p ln p - (1 - p) ln(1 - p) in nats, elementwise, with 0 ln 0 = 0.

    Args:
        p: array of probabilities in [0, 1].
    """
    p = np.asarray(p, dtype=np.float64)
    return -(xlogy(p, p) + xlogy(1.0 - p, 1.0 - p))


def bald_from_samples(samples: np.ndarray) -> np.ndarray:
    """Monte-Carlo mutual information I(y; w | q_j) from sampled probabilities.

    Args:
        samples: (S, N) float64 in [0, 1], p(y=1 | q_j, w_s) for S posterior draws w_s (S >= 1).

    Returns:
        (N,) float64 >= 0, nats: H[mean_s p_sj] - mean_s H[p_sj].
    """
    p = np.asarray(samples, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 1 or p.shape[1] < 1:
        raise ValueError(f"samples must have shape (n_samples, N) with both >= 1, got {p.shape}")
    if not (np.all(np.isfinite(p)) and p.min() >= 0.0 and p.max() <= 1.0):
        raise ValueError("samples must be probabilities in [0, 1]")
    # Jensen: the difference is >= 0; rounding can make it -1e-17.
    return np.maximum(binary_entropy(p.mean(axis=0)) - binary_entropy(p).mean(axis=0), 0.0)


def _paired(mean: np.ndarray, variance: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Two finite (N,) float arrays of equal shape, or a ValueError naming them."""
    mean = np.asarray(mean, dtype=np.float64)
    variance = np.asarray(variance, dtype=np.float64)
    if mean.ndim != 1 or variance.shape != mean.shape:
        raise ValueError(f"{name} and variance must be (N,) arrays of equal shape, got {mean.shape} and {variance.shape}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(variance))):
        raise ValueError(f"{name} and variance must be finite")
    return mean, variance


def bald_from_moments(mu: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """Mutual information I(y; w | q) of a Beta moment-matched to f(q) (module docstring).

    Args:
        mu: (N,) mean of f(q) in [0, 1] (the SBHM's mu_f).
        variance: (N,) variance of f(q) (diag Sigma_f); negative Monte-Carlo values count as 0 and values
            above mu (1 - mu), the largest a distribution on [0, 1] can have, are clipped to it.

    Returns:
        (N,) float64 >= 0, nats.
    """
    mu, variance = _paired(mu, variance, "mu")
    if mu.size and (mu.min() < 0.0 or mu.max() > 1.0):
        raise ValueError("mu must lie in [0, 1]")
    bernoulli_variance = mu * (1.0 - mu)
    informative = (variance > 0.0) & (bernoulli_variance > 0.0)
    v = np.where(informative, np.minimum(variance, bernoulli_variance), 1.0)
    nu = np.clip(np.where(informative, bernoulli_variance / v - 1.0, 1.0), 0.0, _MAX_CONCENTRATION)
    a, b = mu * nu, (1.0 - mu) * nu
    with np.errstate(invalid="ignore", divide="ignore"):
        expected_entropy = digamma(nu + 1.0) - (a * digamma(a + 1.0) + b * digamma(b + 1.0)) / np.where(nu > 0, nu, 1.0)
    # nu -> 0 is f on {0, 1}: E[H(f)] = 0.
    expected_entropy = np.where(nu > 0.0, expected_entropy, 0.0)
    gain = np.maximum(binary_entropy(mu) - expected_entropy, 0.0)
    return np.where(informative & (nu < _MAX_CONCENTRATION), gain, 0.0)


def bald_from_latent(mean: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """I(y; w | q) = H[E sigmoid(a)] - E H[sigmoid(a)] for a ~ N(mean, variance), by quadrature
    (:func:`bro_console.core.sbhm.sigmoid_gaussian_expectations`; accurate for any variance).

    Args:
        mean, variance: (N,) latent moments (``PredictiveMoments.latent_mean`` / ``latent_variance``).

    Returns:
        (N,) float64 >= 0, nats.
    """
    mean, variance = _paired(mean, variance, "mean")
    first, _, entropy = sigmoid_gaussian_expectations(mean, variance)
    return np.maximum(binary_entropy(np.clip(first, 0.0, 1.0)) - entropy, 0.0)


def posterior_samples(sbhm: SBHM, points: np.ndarray, n_samples: int, rng: np.random.Generator) -> np.ndarray:
    """Draws f_s = sigmoid(Phi w_s), w_s = m + L^-T z_s, z_s ~ N(0, I), L L^T the precision (SPEC section 2).

    With the same generator state these are exactly the draws behind ``SBHM.predict``'s Sigma_f.

    Args:
        sbhm: the map (uses its public ``mean``, ``cholesky_factor()`` and ``features()``).
        points: (N, D) float64, metres, scene frame (D as the map's hinge points).
        n_samples: S >= 1.
        rng: random generator.

    Returns:
        (S, N) float64 in (0, 1).
    """
    if not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    phi = sbhm.features(points)
    z = rng.standard_normal((sbhm.dim, int(n_samples)))
    weights = sbhm.mean[:, None] + solve_triangular(sbhm.cholesky_factor(), z, lower=True, trans="T", check_finite=False)
    return sigmoid(phi @ weights).T
