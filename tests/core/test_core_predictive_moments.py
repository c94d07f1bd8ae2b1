"""Exact predictive moments (issue 21): against independent integrals, and the same q* whatever seed."""

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import expit
from scipy.stats import norm

from bro_console.core.acquisition import (
    ACQUISITION_FUNCTIONS,
    acquisition_values_from_moments,
    select_acquisition_point_from_moments,
)
from bro_console.core.information import bald_from_latent, binary_entropy
from bro_console.core.sbhm import SBHM, sigmoid, sigmoid_gaussian_expectations, with_marginal_variances
from bro_console.loop import stages
from bro_console.loop.settings import LoopSettings


def grid(n: int, spacing: float = 0.005) -> np.ndarray:
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


def fitted_map(seed: int, n: int = 14, members: int = 20) -> tuple[SBHM, np.ndarray]:
    """A map after one update on a partly seen grid with two attachment discs and 15 % label noise."""
    rng = np.random.default_rng(seed)
    queries = grid(n)
    centres = queries[rng.choice(len(queries), 2, replace=False)]
    truth = (np.min(np.linalg.norm(queries[:, None] - centres[None], axis=2), axis=1) < 0.012).astype(int)
    visible = np.flatnonzero(rng.random(len(queries)) < 0.6)
    votes = np.repeat(truth[visible], members)
    labels = np.where(rng.random(votes.size) < 0.15, 1 - votes, votes)
    sbhm = SBHM(queries)
    sbhm.update(np.repeat(queries[visible], members, axis=0), labels, n_iter=20)
    return sbhm, queries


def test_difference_variance_matches_monte_carlo_of_the_latent_pair():
    """Var[f(q) - f(q+)] against 400k exact draws of the bivariate latent (a(q), a(q+))."""
    sbhm, queries = fitted_map(1)
    moments = sbhm.predictive_moments(queries)
    best = moments.best_index
    phi = sbhm.features(queries)
    cov_latent = phi @ sbhm.covariance() @ phi.T
    rng = np.random.default_rng(0)
    for j in (0, 37, 101, best):
        pair = np.array([j, best])
        draws = rng.multivariate_normal(moments.latent_mean[pair], cov_latent[np.ix_(pair, pair)], 400_000)
        expected = np.var(sigmoid(draws[:, 0]) - sigmoid(draws[:, 1]))
        assert moments.difference_variance[j] == pytest.approx(expected, abs=3e-3)
    assert moments.difference_variance[best] == 0.0
    assert np.all(moments.difference_variance >= 0.0)


@pytest.mark.parametrize("mean,variance", [(-2.0, 0.5), (0.3, 4.0), (1.5, 25.0), (0.0, 1e4), (30.0, 2e4),
                                           (-7.0, 1e-3), (0.2, 1e-14)])
def test_expectations_and_bald_match_adaptive_integration(mean, variance):
    """E sigmoid, E sigmoid^2, E H(sigmoid) and BALD against scipy's adaptive quadrature, from a narrow
    latent to the prior's (s of order 100, where Gauss-Hermite misses sigmoid's unit-width step)."""
    sd = np.sqrt(variance)
    lo, hi = mean - 12 * sd, mean + 12 * sd

    def expect(g):
        if sd < 1e-6:
            return float(g(mean))
        return quad(lambda a: g(a) * norm.pdf(a, mean, sd), lo, hi, points=[0.0] if lo < 0 < hi else None,
                    limit=800, epsabs=1e-12)[0]

    sig = expit
    first, second, entropy = sigmoid_gaussian_expectations(np.array([mean]), np.array([variance]))
    assert first[0] == pytest.approx(expect(sig), abs=1e-8)
    assert second[0] == pytest.approx(expect(lambda a: sig(a) ** 2), abs=1e-8)
    want_entropy = expect(lambda a: binary_entropy(np.array(sig(a))))
    assert entropy[0] == pytest.approx(want_entropy, abs=1e-8)
    bald = bald_from_latent(np.array([mean]), np.array([variance]))[0]
    assert bald == pytest.approx(max(binary_entropy(np.array(expect(sig))) - want_entropy, 0.0), abs=1e-7)


def test_moments_agree_with_the_maps_other_predictions():
    sbhm, queries = fitted_map(2)
    moments = sbhm.predictive_moments(queries)
    np.testing.assert_array_equal(moments.mu, sbhm.predict_mean(queries))
    np.testing.assert_allclose(moments.std, sbhm.predict_std(queries), rtol=0, atol=1e-15)
    _, mc = sbhm.predict(queries, n_samples=8000, rng=np.random.default_rng(3))
    # Monte-Carlo error of a variance from 8000 draws: about 2 % relative; 10 % is 6 standard errors.
    np.testing.assert_allclose(moments.variance, np.diag(mc), rtol=0.1, atol=1e-4)


@pytest.mark.parametrize("data_seed", [3, 4])
def test_same_data_gives_the_same_q_star_whatever_sampling_seed(data_seed):
    """Issue 21: EI, nEI, UCB and BALD choose q* from exact moments, so 5 seeds of the loop's predict
    generator give one q* (and bit-identical acquisition values) for each; only Sigma_f's draws change."""
    sbhm, queries = fitted_map(data_seed)
    settings = LoopSettings()
    posteriors = [stages.predict(sbhm, queries, settings, np.random.default_rng(seed)) for seed in range(5)]
    assert not np.array_equal(posteriors[0].cov, posteriors[1].cov)  # the draws did change
    for name in ACQUISITION_FUNCTIONS:
        if name == "random":
            continue
        picks = {select_acquisition_point_from_moments(name, p.moments, np.random.default_rng(s))
                 for s, p in enumerate(posteriors)}
        assert len(picks) == 1, name
        values = [acquisition_values_from_moments(name, p.moments) for p in posteriors]
        for other in values[1:]:
            np.testing.assert_array_equal(values[0], other)
    for p in posteriors:  # the record's Sigma_f carries the exact marginals on its diagonal
        np.testing.assert_allclose(np.diag(p.cov), p.moments.variance, rtol=0, atol=1e-15)


def test_with_marginal_variances_keeps_correlations_and_definiteness():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(6, 6))
    cov = a @ a.T
    variance = rng.uniform(0.01, 0.2, 6)
    out = with_marginal_variances(cov, variance)
    np.testing.assert_allclose(np.diag(out), variance)
    corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    np.testing.assert_allclose(out / np.sqrt(np.outer(variance, variance)), corr, atol=1e-12)
    assert np.linalg.eigvalsh(out).min() > -1e-12


def test_nei_s_difference_variance_is_computed_once_and_only_when_read(monkeypatch):
    """The quasi-Monte-Carlo difference variance (0.1 s on a 2.5 mm grid) waits for its first read: EI, UCB
    and BALD never pay for it, nEI computes it once and gets the same values as computed at once."""
    from bro_console.core import sbhm as sbhm_module

    sbhm, queries = fitted_map(3)
    best = sbhm.predictive_moments(queries).best_index
    phi = sbhm.features(queries)
    cross = phi @ sbhm.covariance() @ phi[best]
    eager = sbhm_module.sigmoid_gaussian_difference_variance(*sbhm.latent_moments(queries), cross, best)
    calls = []
    original = sbhm_module.sigmoid_gaussian_difference_variance
    monkeypatch.setattr(sbhm_module, "sigmoid_gaussian_difference_variance",
                        lambda *args: calls.append(1) or original(*args))
    moments = sbhm.predictive_moments(queries)
    for name in ("ei", "ucb", "bald"):
        acquisition_values_from_moments(name, moments)
    assert calls == []
    first = acquisition_values_from_moments("nei", moments)
    np.testing.assert_array_equal(acquisition_values_from_moments("nei", moments), first)
    assert calls == [1]
    np.testing.assert_allclose(moments.difference_variance, eager, rtol=1e-9, atol=1e-15)
