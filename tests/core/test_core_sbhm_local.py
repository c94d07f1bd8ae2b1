"""The local SBHM solver (issue 25) against the exact dense ones: the naive per-row implementation, and
SBHM's data-space solver, on random problems."""

import numpy as np
import pytest
from test_core_sbhm import ensemble_data, grid, naive_features, naive_update

from bro_console.core import sbhm as sbhm_module
from bro_console.core.sbhm import SBHM, sigmoid, sigmoid_gaussian_difference_variance, sigmoid_gaussian_moments
from bro_console.core.sbhm_local import LocalPosterior, LocalSettings, PriorKernel, lattice_axes, partition_of_unity

WHOLE = LocalSettings(tile_m=1.0, halo_m=1.0)  # one window holding every point: the local solver is then exact


def naive_moments(m, s, phi):
    """Probit mean, exact std and the latent covariance of a = Phi w for w ~ N(m, s)."""
    latent_mean, latent_cov = phi @ m, phi @ s @ phi.T
    variance = np.diag(latent_cov)
    mu = sigmoid(latent_mean / np.sqrt(1.0 + np.pi * variance / 8.0))
    return mu, np.sqrt(sigmoid_gaussian_moments(latent_mean, variance)[1]), latent_cov


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_window_is_the_exact_posterior_over_sequential_updates(seed):
    """With a window holding every point only conjugate-gradient rounding separates local from exact."""
    rng = np.random.default_rng(seed)
    queries = grid(int(rng.integers(5, 8)), spacing=float(rng.uniform(0.003, 0.006)))
    gamma, prior = 1e4, float(10.0 ** rng.uniform(-1, 4))
    sbhm = SBHM(queries, gamma=gamma, prior_variance=prior)
    m, s = np.zeros(len(queries) + 1), prior * np.eye(len(queries) + 1)
    for _ in range(2):
        pts, labels = ensemble_data(rng, queries, members=int(rng.integers(1, 6)), visible=float(rng.uniform(0.3, 0.9)))
        sbhm.update(pts, labels, n_iter=10, solver="local", local_settings=WHOLE)
        m, s = naive_update(m, s, naive_features(pts, queries, gamma), labels, 10)
    phi = naive_features(queries, queries, gamma)
    mu, std, latent_cov = naive_moments(m, s, phi)
    np.testing.assert_allclose(sbhm.predict_mean(queries), mu, atol=1e-7)
    np.testing.assert_allclose(sbhm.predict_std(queries), std, atol=1e-7)
    moments = sbhm.predictive_moments(queries)
    best = int(np.argmax(mu))
    np.testing.assert_allclose(moments.latent_variance, np.diag(latent_cov), rtol=1e-6, atol=1e-9)
    # The weight posterior rebuilt from the pseudo-observations is the naive one.
    np.testing.assert_allclose(sbhm.precision, np.linalg.inv(s), rtol=1e-6, atol=1e-6 * np.abs(sbhm.precision).max())
    np.testing.assert_allclose(sbhm.mean, m, rtol=1e-5, atol=1e-5 * np.abs(m).max())
    assert moments.best_index == best
    naive_difference = sigmoid_gaussian_difference_variance(phi @ m, np.diag(latent_cov), latent_cov[:, best], best)
    np.testing.assert_allclose(moments.difference_variance, naive_difference, atol=1e-7)


def test_nei_cross_covariance_is_exact():
    rng = np.random.default_rng(3)
    queries = grid(7)
    sbhm, dense = SBHM(queries, prior_variance=1.0), SBHM(queries, prior_variance=1.0)
    pts, labels = ensemble_data(rng, queries)
    sbhm.update(pts, labels, solver="local", local_settings=LocalSettings(tile_m=0.01, halo_m=0.01))
    dense.update(pts, labels, solver="data")
    best = 17
    window = sbhm.local_posterior()
    assert window is not None
    exact = dense.features(queries) @ dense.covariance() @ dense.features(queries[best:best + 1])[0]
    # The local map's own xi differ slightly from the dense map's (windowed variances), so compare against the
    # exact covariance of the local map's own posterior.
    own = sbhm.features(queries) @ sbhm.covariance() @ sbhm.features(queries[best:best + 1])[0]
    np.testing.assert_allclose(window.covariance_with(queries, queries[best]), own, atol=1e-6 * np.abs(own).max())
    np.testing.assert_allclose(own, exact, atol=1e-2 * np.abs(exact).max())


@pytest.mark.parametrize("seed", [0, 1])
def test_windowed_variances_meet_the_issue_bound_under_the_converged_prior(seed):
    """Default tiles and halo, prior variance 1: p and std within 1e-3 of the exact dense solver."""
    rng = np.random.default_rng(seed)
    queries = grid(24)
    pts, labels = ensemble_data(rng, queries, members=10, visible=0.7)
    local, dense = SBHM(queries, prior_variance=1.0), SBHM(queries, prior_variance=1.0)
    local.update(pts, labels, solver="local")
    dense.update(pts, labels, solver="data")
    windowed = local.local_posterior()
    assert windowed is not None and len(windowed.windows) > 4
    assert np.abs(local.predict_mean(queries) - dense.predict_mean(queries)).max() < 1e-3
    assert np.abs(local.predict_std(queries) - dense.predict_std(queries)).max() < 1e-3


def test_first_update_bound_is_the_exact_one():
    rng = np.random.default_rng(4)
    queries = grid(6)
    pts, labels = ensemble_data(rng, queries)
    local, dense = SBHM(queries), SBHM(queries)
    local_result = local.update(pts, labels, n_iter=8, solver="local", local_settings=WHOLE)
    dense_result = dense.update(pts, labels, n_iter=8, solver="data")
    np.testing.assert_allclose(local_result.elbo, dense_result.elbo, rtol=1e-7)
    np.testing.assert_allclose(local_result.mean_norm, dense_result.mean_norm, rtol=1e-6)


def test_local_state_round_trip_and_continuation():
    rng = np.random.default_rng(5)
    queries = grid(8)
    sbhm = SBHM(queries, prior_variance=1.0)
    sbhm.update(*ensemble_data(rng, queries), solver="local", local_settings=LocalSettings(0.015, 0.01))
    state = sbhm.to_dict()
    assert "precision" not in state and state["data_weights"].shape == (len(sbhm.data_points),)
    restored = SBHM.from_dict(state)
    np.testing.assert_array_equal(restored.predict_mean(queries), sbhm.predict_mean(queries))
    pts, labels = ensemble_data(rng, queries)
    for m in (sbhm, restored):
        m.update(pts, labels, solver="local", local_settings=LocalSettings(0.015, 0.01))
    np.testing.assert_allclose(restored.predict_std(queries), sbhm.predict_std(queries), atol=1e-12)
    # A dense update continues from the local map's exact posterior.
    exact = SBHM.from_dict(state)
    exact.update(pts, labels, solver="data")
    assert exact.local is None and "precision" in exact.to_dict()


def test_auto_takes_local_only_where_it_meets_the_bound():
    big = grid(40)  # d = 1601
    assert SBHM(big, prior_variance=1.0).auto_solver(1000) == "local"
    assert SBHM(big, prior_variance=1e4).auto_solver(1000) == "data"  # the paper's prior: windows err
    assert SBHM(grid(10), prior_variance=1.0).auto_solver(50) == "data"
    assert SBHM(grid(10), prior_variance=1.0).auto_solver(500) == "weight"
    scattered = np.random.default_rng(0).random((1700, 2)) * 0.1
    assert SBHM(scattered, prior_variance=1.0).auto_solver(1000) == "data"  # not a lattice


def test_states_without_pseudo_observations_refuse_the_local_solver():
    rng = np.random.default_rng(6)
    queries = grid(5)
    sbhm = SBHM(queries)
    sbhm.update(*ensemble_data(rng, queries))
    old = {k: v for k, v in sbhm.to_dict().items() if not k.startswith("data_")}
    restored = SBHM.from_dict(old)
    assert restored.data_points is None and restored.auto_solver(10) == "data"
    with pytest.raises(ValueError, match="pseudo-observations"):
        restored.update(*ensemble_data(rng, queries), solver="local")
    # An initial prior saved the old way (mean 0, precision I / sigma) still has (empty) pseudo-observations.
    old_prior = {"hinge_points": queries, "gamma": 1e4, "prior_variance": 1e4, "mean": np.zeros(26),
                 "precision": np.eye(26) / 1e4}
    assert SBHM.from_dict(old_prior).data_points is not None
    # A fresh map saves only its (empty) pseudo-observations, not a d x d identity.
    assert "precision" not in SBHM(queries).to_dict()


def test_prior_kernel_matches_the_feature_sums():
    rng = np.random.default_rng(7)
    hinges = grid(6)
    kernel = PriorKernel(hinges, 1e4, 3.0)
    assert lattice_axes(hinges) is not None and lattice_axes(hinges[:-1]) is None
    a, b = rng.random((5, 2)) * 0.03, rng.random((4, 2)) * 0.03
    phi_a, phi_b = naive_features(a, hinges, 1e4)[:, 1:], naive_features(b, hinges, 1e4)[:, 1:]
    np.testing.assert_allclose(kernel(a, b), 3.0 * phi_a @ phi_b.T, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(kernel.diagonal(a), 3.0 * np.sum(phi_a**2, axis=1), rtol=1e-12)
    index = kernel.lattice_index(hinges[[3, 8, 20]])
    assert index is not None and kernel.lattice_index(a) is None
    values = np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(kernel.lattice_matvec(index, values)[kernel.lattice_index(hinges)],
                               kernel(hinges, hinges[[3, 8, 20]]) @ values, rtol=1e-10, atol=1e-12)
    columns = np.stack([values, -3.0 * values], axis=1)
    np.testing.assert_allclose(kernel.lattice_matvec(index, columns)[kernel.lattice_index(hinges)],
                               kernel(hinges, hinges[[3, 8, 20]]) @ columns, rtol=1e-10, atol=1e-12)
    other = kernel.lattice_index(hinges[[0, 8, 35, 14]])
    assert other is not None
    np.testing.assert_allclose(kernel.lattice_block(index, other), kernel(hinges[[3, 8, 20]], hinges[[0, 8, 35, 14]]),
                               rtol=1e-12, atol=1e-14)
    # The weight-space mean sigma [1, Phi^T] alpha, on and off the lattice.
    phi_hinges = naive_features(hinges[[3, 8, 20]], hinges, 1e4)
    np.testing.assert_allclose(kernel.weight_mean(hinges[[3, 8, 20]], values), 3.0 * phi_hinges.T @ values, rtol=1e-12)
    np.testing.assert_allclose(kernel.weight_mean(a[:3], values), 3.0 * naive_features(a[:3], hinges, 1e4).T @ values,
                               rtol=1e-12)
    # Off the lattice the kernel sums over every hinge.
    scattered = PriorKernel(hinges[:-1], 1e4, 3.0)
    phi_short = naive_features(a, hinges[:-1], 1e4)[:, 1:]
    np.testing.assert_allclose(scattered(a, a), 3.0 * phi_short @ phi_short.T, rtol=1e-12, atol=1e-14)


def test_scattered_hinges_and_points_off_the_lattice():
    """Hinges that form no lattice: the local solver falls back to dense kernel blocks and stays exact."""
    rng = np.random.default_rng(8)
    hinges = rng.random((30, 2)) * 0.03
    pts = np.repeat(rng.random((12, 2)) * 0.03, 3, axis=0)
    labels = (rng.random(len(pts)) < 0.4).astype(float)
    local, dense = SBHM(hinges, prior_variance=2.0), SBHM(hinges, prior_variance=2.0)
    local.update(pts, labels, solver="local", local_settings=WHOLE)
    dense.update(pts, labels, solver="weight")
    probe = rng.random((9, 2)) * 0.03
    np.testing.assert_allclose(local.predict_mean(probe), dense.predict_mean(probe), atol=1e-8)
    np.testing.assert_allclose(local.predict_std(probe), dense.predict_std(probe), atol=1e-8)


def test_accelerated_local_em_reaches_plain_local_ems_fixed_point():
    """SQUAREM on the local solver, safeguarded by the residual: the same fixed point in no more iterations."""
    rng = np.random.default_rng(9)
    queries = grid(10)
    pts, labels = ensemble_data(rng, queries, members=8)
    maps = {flag: SBHM(queries, prior_variance=1.0) for flag in (False, True)}
    results = {flag: m.update(pts, labels, n_iter=500, tol=1e-6, accelerate=flag, solver="local",
                              local_settings=LocalSettings(0.02, 0.015)) for flag, m in maps.items()}
    assert results[True].converged and results[False].converged
    assert results[True].iterations <= results[False].iterations
    np.testing.assert_allclose(maps[True].predict_mean(queries), maps[False].predict_mean(queries), atol=1e-5)


def _local_map(seed, settings=LocalSettings(0.02, 0.015)):
    rng = np.random.default_rng(seed)
    queries = grid(16)
    sbhm = SBHM(queries, prior_variance=1.0)
    sbhm.update(*ensemble_data(rng, queries, members=4), solver="local", local_settings=settings)
    windowed = sbhm.local_posterior()
    assert windowed is not None and len(windowed.windows) > 4
    return rng, sbhm, windowed


def test_partition_of_unity_weights():
    rng = np.random.default_rng(10)
    low, high, halo = np.array([0.0, 0.0]), np.array([0.08, 0.08]), 0.03
    x = rng.uniform(-halo, 0.08 + halo, size=(200, 2))
    f = partition_of_unity(x, low, high, halo)
    assert np.all((f >= 0) & (f <= 1))
    np.testing.assert_allclose(partition_of_unity(np.array([[0.04, 0.04]]), low, high, halo), 1.0)  # a halo inside
    np.testing.assert_allclose(partition_of_unity(np.array([[-halo, 0.04], [0.0, 0.04]]), low, high, halo), [0.0, 0.5],
                               atol=1e-15)
    np.testing.assert_array_equal(partition_of_unity(x, low, high, 0.0), 1.0)


@pytest.mark.parametrize("seed", [11, 12])
def test_weighted_schwarz_preconditioner_is_spd_and_the_solves_exact(seed):
    """P = sum_w E_w D_w A_w^-1 D_w E_w^T with sum_w D_w^2 = 1; CG on A = K_g + W^-1 against a dense solve."""
    rng, _, windowed = _local_map(seed)
    u = len(windowed.weights)
    np.testing.assert_allclose(windowed.partition_sums(), 1.0, rtol=1e-12)
    preconditioner = windowed.precondition(np.eye(u))
    np.testing.assert_allclose(preconditioner, preconditioner.T, atol=1e-10 * np.abs(preconditioner).max())
    assert np.linalg.eigvalsh(preconditioner).min() > 0
    matrix = windowed.kernel(windowed.points, windowed.points) + np.diag(1.0 / windowed.weights)
    rhs = rng.standard_normal((u, 2))
    solved, iterations = windowed.solve(rhs, np.zeros_like(rhs), 1e-12)
    np.testing.assert_allclose(solved, np.linalg.solve(matrix, rhs), rtol=1e-8, atol=1e-10 * np.abs(solved).max())
    assert 0 < iterations < 40


def test_windows_are_refactored_only_where_their_weights_moved():
    """An E-step refactors just the windows holding a changed weight, and its moments are a fresh
    posterior's at those weights; weights within reuse_within keep every factor."""
    rng, sbhm, windowed = _local_map(13)
    weights = windowed.weights.copy()
    first = windowed.windows[0]
    moved = weights.copy()
    moved[first.members[-first.n_owned:]] *= 1.5
    before = [factor.copy() for factor in windowed.factors]
    iterate = windowed.e_step(moved)
    touched = [np.any(np.isin(w.members, first.members[-first.n_owned:])) for w in windowed.windows]
    assert 0 < sum(touched) < len(touched)
    for factor, old, hit in zip(windowed.factors, before, touched):
        assert np.array_equal(factor, old) != hit
    fresh = LocalPosterior(windowed.kernel, windowed.points, windowed.targets, windowed.settings, sbhm.tiling_bounds())
    exact = fresh.e_step(moved)
    np.testing.assert_allclose(iterate.latent_variance, exact.latent_variance, rtol=1e-9)
    np.testing.assert_allclose(iterate.latent_mean, exact.latent_mean, atol=1e-8 * np.abs(exact.latent_mean).max())
    np.testing.assert_allclose(iterate.log_det, exact.log_det, rtol=1e-9)
    # Within the reuse fraction every factor is kept; the windowed variances move by about 2 eps at most.
    nudged = moved * (1.0 + 1e-9 * rng.random(len(moved)))
    kept = [factor.copy() for factor in windowed.factors]
    close = windowed.e_step(nudged, reuse_within=1e-8)
    assert all(np.array_equal(factor, old) for factor, old in zip(windowed.factors, kept))
    np.testing.assert_allclose(close.latent_variance, fresh.e_step(nudged).latent_variance, rtol=1e-8)


def test_loose_early_solves_reach_the_strict_posterior(monkeypatch):
    """The EM's loosely solved early E-steps end at the posterior of E-steps all solved to cg_tol."""
    rng = np.random.default_rng(14)
    queries = grid(20)
    pts, labels = ensemble_data(rng, queries, members=10)
    loose = SBHM(queries, prior_variance=1.0)
    loose.update(pts, labels, solver="local")
    monkeypatch.setattr(sbhm_module, "LOCAL_LOOSE_CG_TOL", LocalSettings().cg_tol)
    monkeypatch.setattr(sbhm_module, "LOCAL_CG_PER_CHANGE", 0.0)
    strict = SBHM(queries, prior_variance=1.0)
    strict.update(pts, labels, solver="local")
    np.testing.assert_allclose(loose.predict_mean(queries), strict.predict_mean(queries), atol=1e-7)
    np.testing.assert_allclose(loose.predict_std(queries), strict.predict_std(queries), atol=1e-7)
