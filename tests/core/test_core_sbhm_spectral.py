"""The spectral SBHM solver (issue 25) against the exact dense ones: the naive per-row implementation, and
SBHM's data-space solver, on random problems on hinge lattices finer than the RBF."""

import numpy as np
import pytest
from test_core_sbhm import ensemble_data, grid, naive_features, naive_update
from test_core_sbhm_local import naive_moments

from bro_console.core.sbhm import SBHM, sigmoid_gaussian_difference_variance
from bro_console.core.sbhm_spectral import SpectralBasis, SpectralSettings

GAMMA = 1e4


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_sequential_updates_match_the_naive_dense_posterior(seed):
    """Two updates, each 10 EM iterations, under a random prior variance from 0.1 to 1e4: the reduced
    posterior's moments agree with the paper's row-by-row equations over every hinge."""
    rng = np.random.default_rng(seed)
    queries = grid(int(rng.integers(10, 13)), spacing=float(rng.uniform(0.0015, 0.0025)))
    prior = float(10.0 ** rng.uniform(-1, 4))
    sbhm = SBHM(queries, gamma=GAMMA, prior_variance=prior)
    d = len(queries) + 1
    settings = SpectralSettings(1e-9, covariance_tol=None)
    assert sbhm.spectral_basis(settings).dim < 0.8 * d  # modes were dropped
    m, s = np.zeros(d), prior * np.eye(d)
    for _ in range(2):
        pts, labels = ensemble_data(rng, queries, members=int(rng.integers(1, 4)), visible=float(rng.uniform(0.4, 0.9)))
        sbhm.update(pts, labels, n_iter=10, solver="spectral", spectral_settings=settings)
        m, s = naive_update(m, s, naive_features(pts, queries, GAMMA), labels, 10)
    assert sbhm.spectral is not None and sbhm.compact
    mu, std, latent_cov = naive_moments(m, s, naive_features(queries, queries, GAMMA))
    np.testing.assert_allclose(sbhm.predict_mean(queries), mu, atol=1e-6)
    np.testing.assert_allclose(sbhm.predict_std(queries), std, atol=1e-6)
    moments = sbhm.predictive_moments(queries)
    best = int(np.argmax(mu))
    assert moments.best_index == best
    cross = sbhm.spectral_posterior().covariance_with(queries, queries[best])
    np.testing.assert_allclose(cross, latent_cov[:, best], atol=1e-6 * latent_cov[best, best])


@pytest.mark.parametrize("prior", [1.0, 1e4])
@pytest.mark.parametrize("settings, moments_tol, bound_rtol", [
    (SpectralSettings(covariance_tol=None), 1e-4, 1e-5),  # one dense block: the truncated model, exactly
    (SpectralSettings(), 3e-4, 3e-5),  # the default dense block and light modes (measured: <= 1e-4)
])
def test_the_20_iteration_update_and_its_bound_match_the_exact_data_space_solver(prior, settings, moments_tol,
                                                                                 bound_rtol):
    """The paper's 20 iterations on a 2.5 mm lattice with five members: p, std, nEI's difference variance
    and the whole bound trace against the exact data-space form, under the converged preset's prior and the
    paper's."""
    rng = np.random.default_rng(7)
    queries = grid(24, spacing=0.0025)
    pts, labels = ensemble_data(rng, queries, members=5, visible=0.8)
    exact, spectral = SBHM(queries, GAMMA, prior), SBHM(queries, GAMMA, prior)
    exact_result = exact.update(pts, labels, n_iter=20, solver="data")
    result = spectral.update(pts, labels, n_iter=20, solver="spectral", spectral_settings=settings)
    a, b = exact.predictive_moments(queries), spectral.predictive_moments(queries)
    assert np.max(np.abs(a.mu - b.mu)) < moments_tol
    assert np.max(np.abs(a.std - b.std)) < moments_tol
    assert a.best_index == b.best_index
    assert np.max(np.abs(a.difference_variance - b.difference_variance)) < moments_tol
    np.testing.assert_allclose(result.elbo, exact_result.elbo, rtol=bound_rtol)
    assert result.iterations == exact_result.iterations == 20


def test_the_basis_reproduces_the_lattice_kernel_within_its_dropped_variance():
    """sigma psi(q)^T psi(q') against sigma sum_h phi_h(q) phi_h(q') over every hinge: at the lattice's nodes
    the difference is at most the dropped modes' summed variance (|Q| <= 1), between them within a margin;
    each dropped mode's variance is at most the tolerance, every kept one's above it."""
    rng = np.random.default_rng(3)
    hinges = grid(30, spacing=0.002)
    for sigma, tol in ((1.0, 1e-3), (1e4, 1e-3), (1.0, 1e-7)):
        basis = SpectralBasis(hinges, GAMMA, sigma, SpectralSettings(tol))
        assert 0 < basis.dropped_variance < basis.total_variance * 1e-3
        nodes = hinges[rng.choice(len(hinges), 60, replace=False)]
        between = rng.uniform(0.005, 0.053, (40, 2))
        for points, margin in ((nodes, 1.0), (between, 10.0)):
            full, reduced = naive_features(points, hinges, GAMMA), basis.features(points)
            difference = sigma * np.abs(full @ full.T - reduced @ reduced.T)
            assert 0 < np.max(difference) <= margin * basis.dropped_variance


def test_auto_takes_the_spectral_solver_only_where_it_pays_and_the_points_are_nodes():
    rng = np.random.default_rng(5)
    fine, coarse = grid(40, spacing=0.0025), grid(40, spacing=0.005)
    pts, labels = ensemble_data(rng, fine, members=3, visible=0.8)
    sbhm = SBHM(fine, GAMMA, 1.0)
    assert sbhm.auto_solver(len(np.unique(pts, axis=0)), np.unique(pts, axis=0)) == "spectral"
    assert sbhm.auto_solver(20, pts[:20]) != "spectral"  # few points: the data-space form is cheaper
    off = pts + 0.001
    assert sbhm.auto_solver(len(off), off) != "spectral"  # not on the lattice
    assert SBHM(coarse, GAMMA, 1.0).auto_solver(len(pts), coarse[:len(pts)]) != "spectral"  # no reduction at 5 mm
    sbhm.update(pts, labels, n_iter=3)
    assert sbhm.spectral is not None


def test_points_off_the_lattice_are_refused_and_change_nothing():
    queries = grid(20, spacing=0.0025)
    sbhm = SBHM(queries, GAMMA, 1.0)
    rng = np.random.default_rng(2)
    pts, labels = ensemble_data(rng, queries, members=2)
    sbhm.update(pts, labels, n_iter=3, solver="spectral")
    before = sbhm.predictive_moments(queries).mu.copy()
    with pytest.raises(ValueError, match="hinge lattice"):
        sbhm.update(pts[:5] + 0.0004, labels[:5], n_iter=3, solver="spectral")
    np.testing.assert_array_equal(sbhm.predictive_moments(queries).mu, before)
    assert sbhm.n_updates == 1


def test_off_lattice_predictions_and_3d_hinges_match_the_exact_solver():
    """The loop's hinges are (N, 3) with z = 0; predictions between nodes and off the plane use the
    reduced features directly."""
    rng = np.random.default_rng(4)
    plane = grid(18, spacing=0.002)
    queries = np.column_stack([plane, np.zeros(len(plane))])
    pts, labels = ensemble_data(rng, queries, members=3)
    exact, spectral = SBHM(queries, GAMMA, 1e4), SBHM(queries, GAMMA, 1e4)
    exact.update(pts, labels, n_iter=10, solver="data")
    spectral.update(pts, labels, n_iter=10, solver="spectral", spectral_settings=SpectralSettings(1e-10, covariance_tol=None))
    between = np.column_stack([rng.uniform(0.0, 0.034, (30, 2)), rng.uniform(-0.003, 0.003, 30)])
    for points in (queries, between):
        np.testing.assert_allclose(spectral.predict_mean(points), exact.predict_mean(points), atol=1e-6)
        np.testing.assert_allclose(spectral.predict_std(points), exact.predict_std(points), atol=1e-6)


def test_a_saved_spectral_map_reloads_bit_for_bit_and_keeps_updating():
    rng = np.random.default_rng(6)
    queries = grid(20, spacing=0.0025)
    sbhm = SBHM(queries, GAMMA, 1.0)
    for _ in range(2):
        pts, labels = ensemble_data(rng, queries, members=3)
        sbhm.update(pts, labels, n_iter=5, solver="spectral")
    state = sbhm.to_dict()
    assert "spectral_tol" in state and "precision" not in state
    loaded = SBHM.from_dict(state)
    a, b = sbhm.predictive_moments(queries), loaded.predictive_moments(queries)
    np.testing.assert_array_equal(a.mu, b.mu)
    np.testing.assert_array_equal(a.variance, b.variance)
    np.testing.assert_array_equal(a.difference_variance, b.difference_variance)
    pts, labels = ensemble_data(rng, queries, members=3)
    sbhm.update(pts, labels, n_iter=5, solver="spectral")
    loaded.update(pts, labels, n_iter=5, solver="spectral")
    np.testing.assert_array_equal(sbhm.predict_mean(queries), loaded.predict_mean(queries))
    # the full model's dense posterior, built from the pseudo-observations on demand, agrees
    exact_mean = loaded.features(queries) @ loaded.mean
    np.testing.assert_allclose(exact_mean, loaded.latent_moments(queries)[0], atol=1e-4)


def test_a_spectral_state_whose_points_left_the_lattice_is_refused():
    queries = grid(20, spacing=0.0025)
    sbhm = SBHM(queries, GAMMA, 1.0)
    pts, labels = ensemble_data(np.random.default_rng(8), queries, members=2)
    sbhm.update(pts, labels, n_iter=3, solver="spectral")
    state = sbhm.to_dict()
    state["data_points"] = np.asarray(state["data_points"]) + 1e-4
    with pytest.raises(ValueError, match="not on its hinge lattice"):
        SBHM.from_dict(state)


def test_monte_carlo_draws_of_the_reduced_weights_match_the_exact_marginals():
    rng = np.random.default_rng(9)
    queries = grid(16, spacing=0.0025)
    pts, labels = ensemble_data(rng, queries, members=3)
    sbhm = SBHM(queries, GAMMA, 1.0)
    sbhm.update(pts, labels, n_iter=10, solver="spectral")
    mu, cov = sbhm.predict(queries, n_samples=4000, rng=np.random.default_rng(0))
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), sbhm.predict_std(queries), atol=0.01)
    np.testing.assert_array_equal(mu, sbhm.predict_mean(queries))


@pytest.mark.parametrize("spacing", [0.0025, 0.005])
def test_the_initial_priors_moments_come_from_its_kernel(spacing):
    """Before any update a = w^T phi with w ~ N(0, sigma I): mean 0, Var a(q) = sigma ||phi(q)||^2 and
    Cov(a(q), a(q+)) = sigma phi(q)^T phi(q+) (the naive features, bias included), on and off the lattice."""
    queries = grid(14, spacing=spacing)
    off = np.random.default_rng(1).uniform(0.0, 13 * spacing, (20, 2))
    sigma = 3.0
    fresh = SBHM(queries, GAMMA, sigma)
    for points in (queries, off):
        phi = naive_features(points, queries, GAMMA)
        mean, variance = fresh.latent_moments(points)
        np.testing.assert_array_equal(mean, 0.0)
        np.testing.assert_allclose(variance, sigma * np.sum(phi**2, axis=1), rtol=1e-12)
        moments = fresh.predictive_moments(points)
        naive = naive_moments(np.zeros(len(queries) + 1), sigma * np.eye(len(queries) + 1), phi)
        np.testing.assert_allclose(moments.std, naive[1], rtol=1e-10)
        best = moments.best_index
        cross = sigma * phi @ phi[best]
        expected = sigmoid_gaussian_difference_variance(np.zeros(len(points)), variance, cross, best)
        np.testing.assert_allclose(moments.difference_variance, expected, rtol=1e-9, atol=1e-15)
