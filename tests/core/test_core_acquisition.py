"""Acquisition functions against scipy.stats formulas, their sigma -> 0 limits and the selector."""

import numpy as np
import pytest
from scipy.stats import norm

from bro_console.core.acquisition import (
    acquisition_values,
    expected_improvement,
    expected_improvement_from_moments,
    log_expected_improvement_from_moments,
    noisy_expected_improvement,
    select_acquisition_point,
    upper_confidence_bound,
)


def random_moments(rng, n=40):
    a = rng.normal(size=(n, n)) * 0.1
    cov = a @ a.T / n
    mu = rng.uniform(0.05, 0.95, n)
    return mu, cov


def reference_ei(mu, sigma, best, eps):
    z = (mu - best - eps) / sigma
    return (mu - best - eps) * norm.cdf(z) + sigma * norm.pdf(z)


@pytest.mark.parametrize("eps", [0.0, 0.1, 1.0])
def test_ei_matches_scipy(eps):
    mu, cov = random_moments(np.random.default_rng(0))
    sigma = np.sqrt(np.diag(cov))
    np.testing.assert_allclose(expected_improvement(mu, cov, eps), reference_ei(mu, sigma, mu.max(), eps), rtol=1e-9, atol=1e-300)


def test_nei_matches_scipy():
    mu, cov = random_moments(np.random.default_rng(1))
    best = int(np.argmax(mu))
    sigma_hat = np.sqrt(np.maximum(np.diag(cov) + cov[best, best] - 2 * cov[:, best], 0))
    expected = np.where(sigma_hat > 0, reference_ei(mu, np.where(sigma_hat > 0, sigma_hat, 1), mu[best], 1.0), 0.0)
    np.testing.assert_allclose(noisy_expected_improvement(mu, cov, 1.0), expected, rtol=1e-9, atol=1e-300)
    assert noisy_expected_improvement(mu, cov)[best] == 0.0


def test_ucb_formula():
    mu, cov = random_moments(np.random.default_rng(2))
    np.testing.assert_allclose(upper_confidence_bound(mu, cov, 2.0), mu + 2.0 * np.sqrt(np.diag(cov)))


def test_sigma_zero_limits_have_no_nan():
    improvement = np.array([-0.5, 0.0, 0.3])
    ei = expected_improvement_from_moments(improvement, np.zeros(3))
    np.testing.assert_array_equal(ei, [0.0, 0.0, 0.3])
    # Continuity: tiny sigma approaches the limit.
    np.testing.assert_allclose(expected_improvement_from_moments(improvement, np.full(3, 1e-12)), [0, 0, 0.3], atol=1e-11)
    mu = np.array([0.2, 0.5, 0.9])
    cov = np.zeros((3, 3))
    for fn in (expected_improvement, noisy_expected_improvement, upper_confidence_bound):
        assert np.all(np.isfinite(fn(mu, cov)))
    # Negative MC variances are treated as zero.
    assert np.all(np.isfinite(expected_improvement(mu, -1e-12 * np.eye(3))))


def test_log_ei_is_accurate_in_the_far_tail():
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 60
    sigma = np.array([0.5, 0.1, 0.05, 0.02, 0.01, 0.002])
    improvement = np.full(sigma.shape, -1.0)
    log_ei = log_expected_improvement_from_moments(improvement, sigma)

    def exact_log_ei(imp, s):  # EI = s (pdf(z) + z cdf(z)) in 60-digit arithmetic
        z = mpmath.mpf(imp) / mpmath.mpf(s)
        pdf = mpmath.exp(-z * z / 2) / mpmath.sqrt(2 * mpmath.pi)
        cdf = mpmath.ncdf(z)
        return float(mpmath.log(mpmath.mpf(s) * (pdf + z * cdf)))

    reference = np.array([exact_log_ei(i, s) for i, s in zip(improvement, sigma)])
    # z = -100 and -500: EI underflows to 0 in double precision, log EI stays finite and accurate.
    assert expected_improvement_from_moments(improvement, sigma)[-1] == 0.0
    np.testing.assert_allclose(log_ei, reference, rtol=1e-9)
    np.testing.assert_allclose(np.exp(log_ei[:3]), expected_improvement_from_moments(improvement, sigma)[:3], rtol=1e-9)


def test_log_ei_extreme_tail_is_finite_monotone_and_continuous():
    sigma = np.logspace(-12, -3, 200)  # z from -1e12 to -1e3
    with np.errstate(all="raise"):
        log_ei = log_expected_improvement_from_moments(np.full(sigma.shape, -1.0), sigma)
    assert np.all(np.isfinite(log_ei)) and np.all(np.diff(log_ei) > 0)
    # The two tail forms agree where they meet (z = -1e4).
    near = log_expected_improvement_from_moments(np.array([-1.0, -1.0]), np.array([1 / (1e4 - 1e-6), 1 / (1e4 + 1e-6)]))
    assert abs(near[0] - near[1]) < 1e-6 * abs(near[0])


def test_selector_picks_the_argmax_even_when_ei_underflows():
    mu = np.array([0.9, 0.5, 0.5, 0.5])
    cov = np.diag([1e-6, 1e-4, 4e-4, 2.5e-5])  # sigma 0.001 .. 0.02 -> EI = 0.0 in double everywhere
    assert np.all(expected_improvement(mu, cov) == 0.0)
    assert select_acquisition_point("ei", mu, cov, np.random.default_rng(0)) == 2
    assert select_acquisition_point("nei", mu, cov, np.random.default_rng(0)) == 2


def test_selector_matches_exhaustive_argmax():
    rng = np.random.default_rng(3)
    for _ in range(5):
        mu, cov = random_moments(rng)
        for name in ("ei", "nei", "ucb"):
            assert select_acquisition_point(name, mu, cov, rng) == int(np.argmax(acquisition_values(name, mu, cov)))


def test_random_baseline_is_uniform_and_seeded():
    mu, cov = random_moments(np.random.default_rng(4), n=10)
    picks = [select_acquisition_point("random", mu, cov, np.random.default_rng(s)) for s in range(2000)]
    counts = np.bincount(picks, minlength=10)
    assert counts.min() > 140 and counts.max() < 260
    assert select_acquisition_point("random", mu, cov, np.random.default_rng(9)) == select_acquisition_point(
        "random", mu, cov, np.random.default_rng(9)
    )


def test_allowed_mask_and_bad_input():
    mu, cov = random_moments(np.random.default_rng(5), n=6)
    allowed = np.array([False, True, False, False, True, False])
    assert select_acquisition_point("ucb", mu, cov, np.random.default_rng(0), allowed=allowed) in (1, 4)
    with pytest.raises(ValueError, match="acquisition must be one of"):
        select_acquisition_point("pi", mu, cov, np.random.default_rng(0))
    with pytest.raises(ValueError, match="cov must have shape"):
        expected_improvement(mu, cov[:3, :3])
    with pytest.raises(ValueError, match="finite"):
        upper_confidence_bound(np.full(6, np.nan), cov)
