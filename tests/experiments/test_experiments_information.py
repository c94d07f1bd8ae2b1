"""BALD (expected information gain) against independent formulas: scipy's entropy, numerical
integration over a Beta, and the SBHM's own Monte-Carlo covariance."""

import numpy as np
import pytest
from scipy import integrate, stats

from bro_console.core.acquisition import acquisition_values, select_acquisition_point
from bro_console.core.information import bald_from_moments, bald_from_samples, binary_entropy, posterior_samples
from bro_console.core.sbhm import SBHM


def _bernoulli_entropy(p: float) -> float:
    return float(stats.entropy([p, 1.0 - p]))


def test_bald_from_samples_matches_entropy_decomposition():
    rng = np.random.default_rng(3)
    samples = rng.beta(0.7, 1.3, size=(50, 7))
    samples[:, 0] = 0.5  # all draws agree: no information, whatever the entropy
    samples[:, 1] = np.where(np.arange(50) % 2 == 0, 1.0, 0.0)  # draws disagree totally: I = ln 2
    expected = [
        _bernoulli_entropy(samples[:, j].mean()) - np.mean([_bernoulli_entropy(p) for p in samples[:, j]])
        for j in range(7)
    ]
    result = bald_from_samples(samples)
    np.testing.assert_allclose(result, expected, atol=1e-12)
    assert result[0] == pytest.approx(0.0, abs=1e-15)
    assert result[1] == pytest.approx(np.log(2.0))


@pytest.mark.parametrize("mean, concentration", [(0.3, 2.0), (0.05, 40.0), (0.9, 0.5), (0.5, 1000.0)])
def test_bald_from_moments_is_exact_for_a_beta(mean, concentration):
    a, b = mean * concentration, (1 - mean) * concentration
    variance = mean * (1 - mean) / (concentration + 1)
    expected_entropy, _ = integrate.quad(lambda f: stats.beta.pdf(f, a, b) * _bernoulli_entropy(f), 0, 1, limit=200)
    expected = _bernoulli_entropy(mean) - expected_entropy
    assert bald_from_moments(np.array([mean]), np.array([variance]))[0] == pytest.approx(expected, rel=1e-6, abs=1e-10)


def test_bald_from_moments_limits_and_monte_carlo_agreement():
    mu = np.array([0.2, 0.2, 0.0, 0.7, 0.4])
    variance = np.array([0.0, 0.2 * 0.8, 0.01, 0.7 * 0.3 * 2.0, -1e-9])
    result = bald_from_moments(mu, variance)
    assert result[0] == 0.0 and result[2] == 0.0 and result[4] == 0.0
    assert result[1] == pytest.approx(binary_entropy(0.2))
    assert result[3] == pytest.approx(binary_entropy(0.7))  # clipped to the Bernoulli variance
    draws = np.random.default_rng(0).beta(1.5, 4.0, size=(400_000, 1))
    from_moments = bald_from_moments(draws.mean(axis=0), draws.var(axis=0))
    assert from_moments[0] == pytest.approx(bald_from_samples(draws)[0], rel=5e-3)


def test_bald_rejects_bad_input():
    with pytest.raises(ValueError, match="samples"):
        bald_from_samples(np.full((3, 2), 1.5))
    with pytest.raises(ValueError, match="mu"):
        bald_from_moments(np.array([1.2]), np.array([0.1]))
    with pytest.raises(ValueError, match="variance"):
        bald_from_moments(np.array([0.2, 0.3]), np.array([0.1]))


def _trained_map() -> tuple[SBHM, np.ndarray]:
    xs = np.linspace(0.0, 0.03, 6)
    points = np.array([(x, y) for x in xs for y in xs])
    sbhm = SBHM(points)
    seen = points[:, 0] < 0.015
    sbhm.update(points[seen], (points[seen, 1] < 0.01).astype(int))
    return sbhm, points


def test_posterior_samples_are_the_draws_behind_sigma_f():
    sbhm, points = _trained_map()
    _, cov = sbhm.predict(points, n_samples=300, rng=np.random.default_rng(5))
    samples = posterior_samples(sbhm, points, 300, np.random.default_rng(5))
    assert samples.shape == (300, points.shape[0])
    np.testing.assert_allclose(np.cov(samples.T), cov, atol=1e-14)
    with pytest.raises(ValueError, match="n_samples"):
        posterior_samples(sbhm, points, 0, np.random.default_rng(0))


def test_bald_acquisition_prefers_unobserved_points_and_uses_samples_when_given():
    sbhm, points = _trained_map()
    mu, cov = sbhm.predict(points, n_samples=500, rng=np.random.default_rng(1))
    samples = posterior_samples(sbhm, points, 500, np.random.default_rng(1))
    by_moments = acquisition_values("bald", mu, cov)
    by_samples = acquisition_values("bald", mu, cov, samples=samples)
    np.testing.assert_allclose(by_samples, bald_from_samples(samples))
    unseen = points[:, 0] >= 0.015
    assert by_moments[unseen].mean() > 3 * by_moments[~unseen].mean()
    assert by_samples[unseen].mean() > 3 * by_samples[~unseen].mean()
    rng = np.random.default_rng(0)
    assert select_acquisition_point("bald", mu, cov, rng) == int(np.argmax(by_moments))
    assert select_acquisition_point("bald", mu, cov, rng, samples=samples) == int(np.argmax(by_samples))
    allowed = ~unseen
    picked = select_acquisition_point("bald", mu, cov, rng, allowed=allowed)
    assert allowed[picked] and by_moments[picked] == by_moments[allowed].max()
    with pytest.raises(ValueError, match="samples"):
        select_acquisition_point("bald", mu, cov, rng, samples=samples[:, :3])
