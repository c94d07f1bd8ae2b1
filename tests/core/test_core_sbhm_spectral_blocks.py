"""The spectral SBHM's dense block and light modes (issue 25) against naive dense formulas: the mean over every
kept mode is the exact P^-1 Psi^T t, and every variance, cross-covariance and the bound's log det are those of
the block-diagonal M = diag(P_DD, diag P_FF) (the module docstring of ``bro_console.core.sbhm_spectral``)."""

import numpy as np
import pytest
from scipy.linalg import block_diag
from test_core_sbhm import ensemble_data, grid

from bro_console.core import sbhm_spectral
from bro_console.core.sbhm import SBHM
from bro_console.core.sbhm_spectral import SpectralBasis, SpectralPosterior, SpectralSettings

GAMMA = 1e4


def naive_block_posterior(basis: SpectralBasis, sigma: float, points: np.ndarray, weights: np.ndarray,
                          targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(exact mean, M^-1, log det M) from the reduced features written out row by row."""
    psi = basis.features(points)
    precision = np.eye(basis.dim) / sigma + psi.T @ (weights[:, None] * psi)
    mean = np.linalg.solve(precision, psi.T @ targets)
    dense, light = basis.dense_positions, basis.light_positions
    order = np.concatenate([dense, light])
    blocks = block_diag(precision[np.ix_(dense, dense)], np.diag(np.diag(precision)[light]))
    approximation = np.empty_like(blocks)
    approximation[np.ix_(order, order)] = blocks
    return mean, np.linalg.inv(approximation), float(np.linalg.slogdet(approximation)[1])


@pytest.mark.parametrize("sigma", [1.0, 1e4])
def test_the_mean_is_exact_and_the_covariance_is_the_block_diagonal_ones(sigma):
    rng = np.random.default_rng(int(sigma))
    nodes = grid(22, spacing=0.0025)
    basis = SpectralBasis(nodes, GAMMA, sigma, SpectralSettings())
    assert 1 < basis.dense_dim < basis.dim  # both kinds of mode are present
    observed = rng.random(len(nodes)) < 0.8
    points = nodes[observed]
    weights, targets = rng.uniform(0.05, 3.0, len(points)), rng.normal(0.0, 2.0, len(points))
    posterior = SpectralPosterior(basis, sigma, basis.lattice_index(points), targets)
    iterate = posterior.e_step(weights)
    mean, covariance, log_det = naive_block_posterior(basis, sigma, points, weights, targets)
    assert posterior.mean_iterations > 0
    np.testing.assert_allclose(posterior.mean, mean, rtol=1e-7, atol=1e-9 * np.abs(mean).max())
    psi = basis.features(nodes)
    latent_mean, latent_variance = posterior.moments(nodes)
    np.testing.assert_allclose(latent_mean, psi @ mean, atol=1e-7 * np.abs(psi @ mean).max())
    np.testing.assert_allclose(latent_variance, np.einsum("ij,jk,ik->i", psi, covariance, psi), rtol=1e-8)
    np.testing.assert_allclose(iterate.latent_variance, latent_variance[observed], rtol=1e-12)
    assert iterate.log_det_precision == pytest.approx(log_det, rel=1e-10)
    best = int(rng.integers(len(nodes)))
    np.testing.assert_allclose(posterior.covariance_with(nodes, nodes[best]), psi @ covariance @ psi[best],
                               rtol=1e-8, atol=1e-10 * covariance.max())
    between = rng.uniform(0.0, 0.0525, (25, 2))
    off_mean, off_variance = posterior.moments(between)
    psi_between = basis.features(between)
    np.testing.assert_allclose(off_mean, psi_between @ mean, atol=1e-7 * np.abs(psi @ mean).max())
    np.testing.assert_allclose(off_variance, np.einsum("ij,jk,ik->i", psi_between, covariance, psi_between),
                               rtol=1e-8)
    draws = posterior.sample_weights(np.random.default_rng(0).standard_normal((basis.dim, 20000)))
    np.testing.assert_allclose(np.cov(draws)[np.diag_indices(basis.dim)], np.diag(covariance), rtol=0.05)


def test_one_block_and_the_default_blocks_share_the_mean():
    """The covariance cut changes the covariance only: at the same pseudo-observations the mean is the
    same to the conjugate gradients' tolerance, and the one-block variances are at most a few per mille away."""
    rng = np.random.default_rng(11)
    nodes = grid(20, spacing=0.0025)
    weights, targets = rng.uniform(0.05, 3.0, len(nodes)), rng.normal(0.0, 2.0, len(nodes))
    means = []
    for settings in (SpectralSettings(), SpectralSettings(covariance_tol=None)):
        basis = SpectralBasis(nodes, GAMMA, 1e4, settings)
        posterior = SpectralPosterior(basis, 1e4, basis.lattice_index(nodes), targets)
        posterior.e_step(weights)
        means.append(posterior.lattice_moments())
    (mean_a, variance_a), (mean_b, variance_b) = means
    np.testing.assert_allclose(mean_a, mean_b, atol=1e-8 * np.abs(mean_b).max())
    assert np.max(np.abs(variance_a - variance_b) / variance_b) < 1e-2


def test_the_covariance_cut_is_saved_and_a_state_without_it_reloads_as_one_block():
    rng = np.random.default_rng(12)
    queries = grid(20, spacing=0.0025)
    sbhm = SBHM(queries, GAMMA, 1e4)
    sbhm.update(*ensemble_data(rng, queries, members=3), n_iter=5, solver="spectral")
    state = sbhm.to_dict()
    assert state["spectral_covariance_tol"] == SpectralSettings().covariance_tol
    assert SBHM.from_dict(state).spectral == SpectralSettings()
    del state["spectral_covariance_tol"]  # as saved before the cut existed: one dense block
    older = SBHM.from_dict(state)
    assert older.spectral == SpectralSettings(covariance_tol=None)
    np.testing.assert_allclose(older.latent_moments(queries)[0], sbhm.latent_moments(queries)[0], atol=1e-6)


def test_a_mean_that_does_not_converge_is_refused_and_changes_nothing(monkeypatch):
    rng = np.random.default_rng(13)
    queries = grid(20, spacing=0.0025)
    sbhm = SBHM(queries, GAMMA, 1e4)
    sbhm.update(*ensemble_data(rng, queries, members=3), n_iter=3, solver="spectral")
    before, state = sbhm.predictive_moments(queries).mu.copy(), sbhm.to_dict()
    monkeypatch.setattr(sbhm_spectral, "MEAN_CG_MAX_ITERATIONS", 1)
    with pytest.raises(np.linalg.LinAlgError, match="did not converge"):
        sbhm.update(*ensemble_data(rng, queries, members=3), n_iter=3, solver="spectral")
    assert sbhm.n_updates == 1
    np.testing.assert_array_equal(sbhm.predictive_moments(queries).mu, before)
    np.testing.assert_array_equal(sbhm.to_dict()["data_weights"], state["data_weights"])


def test_maps_of_the_same_lattice_share_one_read_only_basis():
    """The loop copies its map every step and the console rebuilds each record's: the basis (about 30 ms on
    the 2.5 mm BOX) is built once per lattice, prior and settings, and nobody can change it under another map."""
    queries = grid(16, spacing=0.0025)
    sbhm = SBHM(queries, GAMMA, 1e4)
    sbhm.update(*ensemble_data(np.random.default_rng(14), queries, members=2), n_iter=3, solver="spectral")
    copy = SBHM.from_dict(sbhm.to_dict())
    basis = sbhm.spectral_basis(SpectralSettings())
    assert copy.spectral_basis(SpectralSettings()) is basis
    assert SBHM(queries, GAMMA, 1.0).spectral_basis(SpectralSettings()) is not basis
    assert sbhm.spectral_basis(SpectralSettings(covariance_tol=None)) is not basis
    with pytest.raises(ValueError, match="read-only"):
        basis.on_lattice[0][0, 0] = 1.0
    np.testing.assert_array_equal(copy.predict_mean(queries), sbhm.predict_mean(queries))
