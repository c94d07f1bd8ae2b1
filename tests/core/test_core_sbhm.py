"""SBHM against an independent naive dense implementation (per-observation rows, explicit inverses)."""

import numpy as np
import pytest

from bro_console.core.sbhm import SBHM, jaakkola_lambda


def grid(n: int, spacing: float = 0.005) -> np.ndarray:
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


def naive_features(points, hinges, gamma):
    rows = []
    for q in points:
        rows.append([1.0] + [np.exp(-gamma * np.sum((q - x) ** 2)) for x in hinges])
    return np.array(rows)


def naive_update(m_old, s_old, phi_rows, labels, n_iter):
    """Paper's E/M equations row by row; the prior (m_old, s_old) is fixed during EM."""
    s_old_inv = np.linalg.inv(s_old)
    xi = np.zeros(len(labels))
    for _ in range(n_iter):
        precision = s_old_inv.copy()
        rhs = s_old_inv @ m_old
        for phi, y, x in zip(phi_rows, labels, xi):
            lam = 0.125 if x == 0 else (1.0 / (1.0 + np.exp(-x)) - 0.5) / (2.0 * x)
            precision += 2.0 * lam * np.outer(phi, phi)
            rhs += (y - 0.5) * phi
        s_new = np.linalg.inv(precision)
        m_new = s_new @ rhs
        xi = np.array([np.sqrt(phi @ (s_new + np.outer(m_new, m_new)) @ phi) for phi in phi_rows])
    return m_new, s_new


def ensemble_data(rng, queries, members=5, visible=0.7):
    vis = np.flatnonzero(rng.random(len(queries)) < visible)
    truth = (np.linalg.norm(queries - queries.mean(0), axis=1) < 0.008).astype(int)
    pts = np.repeat(queries[vis], members, axis=0)
    flips = rng.random(len(pts)) < 0.2
    labels = np.where(flips, 1 - np.repeat(truth[vis], members), np.repeat(truth[vis], members))
    return pts, labels


def test_two_sequential_updates_match_naive_dense():
    rng = np.random.default_rng(1)
    queries = grid(5)
    gamma, prior = 1e4, 1e4
    sbhm = SBHM(queries, gamma=gamma, prior_variance=prior)
    m, s = np.zeros(26), prior * np.eye(26)
    for _ in range(2):
        pts, labels = ensemble_data(rng, queries)
        sbhm.update(pts, labels, n_iter=20)
        m, s = naive_update(m, s, naive_features(pts, queries, gamma), labels, 20)
        np.testing.assert_allclose(sbhm.mean, m, rtol=1e-6, atol=1e-6 * np.abs(m).max())
        np.testing.assert_allclose(sbhm.precision, np.linalg.inv(s), rtol=1e-6, atol=1e-6 * np.abs(sbhm.precision).max())
    assert sbhm.n_updates == 2


def test_aggregation_equals_unaggregated_rows():
    rng = np.random.default_rng(2)
    queries = grid(6)
    pts, labels = ensemble_data(rng, queries, members=20)
    aggregated = SBHM(queries)
    aggregated.update(pts, labels)
    # Jittering each row by 1e-13 m makes every row distinct: the per-row path, same maths.
    per_row = SBHM(queries)
    per_row.update(pts + rng.uniform(-1e-13, 1e-13, pts.shape), labels)
    np.testing.assert_allclose(aggregated.mean, per_row.mean, rtol=1e-6, atol=1e-8 * np.abs(per_row.mean).max())
    np.testing.assert_allclose(aggregated.precision, per_row.precision, rtol=1e-6, atol=1e-9)


def test_posterior_concentrates_with_more_data():
    rng = np.random.default_rng(3)
    queries = grid(6)
    sbhm = SBHM(queries)
    variances = [sbhm.latent_moments(queries)[1].mean()]
    for _ in range(3):
        sbhm.update(*ensemble_data(rng, queries, visible=1.0))
        variances.append(sbhm.latent_moments(queries)[1].mean())
    assert all(b < a for a, b in zip(variances, variances[1:]))
    # And the map learns the attached blob in the middle.
    truth = np.linalg.norm(queries - queries.mean(0), axis=1) < 0.008
    p = sbhm.predict_mean(queries)
    assert p[truth].mean() > 0.7 and p[~truth].mean() < 0.3


def test_mc_covariance_matches_exact_variance_and_mean():
    rng = np.random.default_rng(4)
    queries = grid(5)
    sbhm = SBHM(queries)
    sbhm.update(*ensemble_data(rng, queries))
    mu_f, cov = sbhm.predict(queries, n_samples=20000, rng=np.random.default_rng(0))
    # Exact moments of sigmoid(a), a ~ N(mu_a, s2), by Gauss-Hermite quadrature (independent of MC).
    mu_a, s2 = sbhm.latent_moments(queries)
    nodes, weights = np.polynomial.hermite_e.hermegauss(80)
    weights = weights / weights.sum()
    values = 1.0 / (1.0 + np.exp(-(mu_a[:, None] + np.sqrt(s2)[:, None] * nodes[None, :])))
    exact_mean = values @ weights
    exact_var = (values**2) @ weights - exact_mean**2
    fourth = ((values - exact_mean[:, None]) ** 4) @ weights
    mc_error = np.sqrt((fourth - exact_var**2) / 20000)  # standard error of a sample variance
    assert np.all(np.abs(np.diag(cov) - exact_var) < 5 * mc_error + 1e-9)
    # The probit approximation of the mean is within its known error (< 0.02) of the exact mean.
    assert np.max(np.abs(mu_f - exact_mean)) < 0.02
    np.testing.assert_array_equal(mu_f, sbhm.predict_mean(queries))
    np.testing.assert_allclose(cov, cov.T)


def test_predict_is_reproducible_with_seed():
    queries = grid(4)
    sbhm = SBHM(queries)
    sbhm.update(queries, np.array([0, 1] * 8))
    a = sbhm.predict(queries, rng=np.random.default_rng(5))[1]
    b = sbhm.predict(queries, rng=np.random.default_rng(5))[1]
    np.testing.assert_array_equal(a, b)


def test_save_load_round_trip_bit_for_bit(tmp_path):
    rng = np.random.default_rng(6)
    queries = grid(5)
    sbhm = SBHM(queries, gamma=5e3, prior_variance=100.0)
    sbhm.update(*ensemble_data(rng, queries))
    path = tmp_path / "map.npz"
    np.savez(path, **sbhm.to_dict())
    with np.load(path) as data:
        restored = SBHM.from_dict({k: data[k] for k in data.files})
    np.testing.assert_array_equal(restored.mean, sbhm.mean)
    np.testing.assert_array_equal(restored.precision, sbhm.precision)
    assert (restored.gamma, restored.prior_variance, restored.n_updates) == (5e3, 100.0, 1)
    # Continuing from the restored map gives exactly the same next posterior.
    pts, labels = ensemble_data(rng, queries)
    sbhm.update(pts, labels)
    restored.update(pts, labels)
    np.testing.assert_array_equal(restored.mean, sbhm.mean)


def test_tolerance_stops_early_and_reports():
    rng = np.random.default_rng(7)
    queries = grid(5)
    sbhm = SBHM(queries)
    result = sbhm.update(*ensemble_data(rng, queries), n_iter=500, tol=1e-3)
    assert result.converged and result.iterations < 500 and result.max_xi_change < 1e-3


@pytest.mark.parametrize(
    "points, labels, message",
    [
        (np.array([[0.0, np.nan]]), np.array([1]), "NaN"),
        (np.array([[0.0, 0.0], [0.005, 0.0]]), np.array([0, 2]), "labels must be 0 or 1, got 2 at index 1"),
        (np.array([[0.0, 0.0]]), np.array([0, 1]), "labels must have shape"),
        (np.array([[0.0, 0.0, 0.0]]), np.array([1]), "points must have shape"),
        (np.array([0.0, 0.0]), np.array([1]), "points must have shape"),
    ],
)
def test_bad_input_raises_and_leaves_map_unchanged(points, labels, message):
    sbhm = SBHM(grid(3))
    sbhm.update(grid(3), np.ones(9, dtype=int))
    mean, precision = sbhm.mean.copy(), sbhm.precision.copy()
    with pytest.raises(ValueError, match=message):
        sbhm.update(points, labels)
    np.testing.assert_array_equal(sbhm.mean, mean)
    np.testing.assert_array_equal(sbhm.precision, precision)
    assert sbhm.n_updates == 1


def test_empty_update_is_a_no_op():
    sbhm = SBHM(grid(3))
    result = sbhm.update(np.zeros((0, 2)), np.zeros(0))
    assert result.n_observations == 0 and sbhm.n_updates == 0
    np.testing.assert_array_equal(sbhm.mean, np.zeros(10))


def test_lambda_limit_and_formula():
    assert jaakkola_lambda(np.array([0.0]))[0] == 0.125
    x = np.array([1e-7, 1e-3, 0.5, 3.0, 40.0])
    direct = (1.0 / (1.0 + np.exp(-x)) - 0.5) / (2.0 * x)
    np.testing.assert_allclose(jaakkola_lambda(x), direct, rtol=1e-7)


def test_covariance_is_inverse_of_precision():
    sbhm = SBHM(grid(3))
    sbhm.update(grid(3), np.array([0, 1, 0, 1, 1, 0, 0, 0, 1]))
    np.testing.assert_allclose(sbhm.covariance() @ sbhm.precision, np.eye(10), atol=1e-8)


def test_warm_start_reaches_the_same_fixed_point():
    rng = np.random.default_rng(8)
    queries = grid(6)
    data = [ensemble_data(rng, queries) for _ in range(3)]
    cold, warm = SBHM(queries), SBHM(queries)
    for pts, labels in data:
        assert cold.update(pts, labels, n_iter=5000, tol=1e-10).converged
        assert warm.update(pts, labels, n_iter=5000, tol=1e-10, warm_start=True).converged
    # Measured: on these maps the warm start saves no iterations (see benchmarks/bench_loop.py).
    np.testing.assert_allclose(warm.predict_mean(queries), cold.predict_mean(queries), atol=1e-6)
    # The remembered xi survive a save/load round trip.
    restored = SBHM.from_dict(warm.to_dict())
    np.testing.assert_array_equal(restored.xi_values, warm.xi_values)


@pytest.mark.parametrize("observed", [False, True])
def test_exact_std_matches_adaptive_integration(observed):
    """predict_std against scipy's adaptive quadrature of Var sigmoid(a), a ~ N(mu_a, s2), at the prior
    (nothing seen: s2 is huge and the std is about 0.5) and after an update."""
    from scipy.integrate import quad
    from scipy.stats import norm

    queries = grid(5)
    sbhm = SBHM(queries)
    if observed:
        sbhm.update(*ensemble_data(np.random.default_rng(4), queries))
    std = sbhm.predict_std(queries)
    mu_a, s2 = sbhm.latent_moments(queries)
    for j in (0, 7, 12, 24):
        sd = np.sqrt(s2[j])
        density = lambda a: norm.pdf(a, mu_a[j], sd)  # noqa: E731
        sig = lambda a: 1.0 / (1.0 + np.exp(-a))  # noqa: E731
        lo, hi = mu_a[j] - 12 * sd, mu_a[j] + 12 * sd
        m1 = quad(lambda a: sig(a) * density(a), lo, hi, points=[0.0], limit=400)[0]
        m2 = quad(lambda a: sig(a) ** 2 * density(a), lo, hi, points=[0.0], limit=400)[0]
        assert std[j] == pytest.approx(np.sqrt(m2 - m1 * m1), abs=2e-3)
    if not observed:
        assert np.all(std > 0.49)  # the wide prior: f is nearly a fair coin everywhere, no structure


def naive_elbo_trace(m_old, s_old, phi_rows, labels, n_iter):
    """Bishop PRML eq. 10.159 per row, explicit inverses and log-determinants: L(xi) of each E-step."""
    s_old_inv = np.linalg.inv(s_old)
    xi = np.zeros(len(labels))
    trace = []
    for _ in range(n_iter):
        lam = np.where(xi == 0, 0.125, (1.0 / (1.0 + np.exp(-xi)) - 0.5) / (2.0 * np.where(xi == 0, 1, xi)))
        precision = s_old_inv + 2.0 * (phi_rows * lam[:, None]).T @ phi_rows
        s_new = np.linalg.inv(precision)
        m_new = s_new @ (s_old_inv @ m_old + phi_rows.T @ (labels - 0.5))
        bound = (0.5 * (np.linalg.slogdet(s_new)[1] - np.linalg.slogdet(s_old)[1])
                 + 0.5 * m_new @ precision @ m_new - 0.5 * m_old @ s_old_inv @ m_old
                 + np.sum(np.log(1.0 / (1.0 + np.exp(-xi))) - xi / 2.0 + lam * xi**2))
        trace.append(bound)
        xi = np.array([np.sqrt(phi @ (s_new + np.outer(m_new, m_new)) @ phi) for phi in phi_rows])
    return np.array(trace)


@pytest.mark.parametrize("hinge_stride", [1, 3])  # 1: data-space form (u < d); 3: weight-space form
def test_elbo_trace_matches_naive_bound_and_never_decreases(hinge_stride):
    queries = grid(6)
    hinges = queries[::hinge_stride]
    rng = np.random.default_rng(8)
    pts, labels = ensemble_data(rng, queries, members=3)
    first = SBHM(hinges, prior_variance=30.0)
    first.update(pts[: len(pts) // 2], labels[: len(pts) // 2])
    second = SBHM.from_dict(first.to_dict())
    result = second.update(pts[len(pts) // 2:], labels[len(pts) // 2:], n_iter=12)
    phi = naive_features(pts[len(pts) // 2:], hinges, 1e4)
    want = naive_elbo_trace(first.mean, first.covariance(), phi, labels[len(pts) // 2:], 12)
    np.testing.assert_allclose(result.elbo, want, rtol=1e-7, atol=1e-6)
    assert np.all(np.diff(result.elbo) >= -1e-7)
    assert result.mean_norm[-1] == pytest.approx(np.linalg.norm(second.mean), rel=1e-9)


def test_accelerated_em_reaches_plain_ems_fixed_point_in_fewer_iterations():
    """SQUAREM changes the path, not the fixed point: both stopped at a tight tolerance give the same map."""
    queries = grid(7)  # nearly separable labels (3 % flipped): plain EM needs hundreds of iterations
    truth = (np.linalg.norm(queries - queries.mean(0), axis=1) < 0.008).astype(int)
    rng = np.random.default_rng(3)
    seen = rng.random(len(queries)) < 0.8
    pts, labels = np.repeat(queries[seen], 5, axis=0), np.repeat(truth[seen], 5)
    labels = np.where(rng.random(len(labels)) < 0.03, 1 - labels, labels)
    plain, fast = SBHM(queries, prior_variance=10.0), SBHM(queries, prior_variance=10.0)
    slow_result = plain.update(pts, labels, n_iter=20000, tol=1e-9)
    fast_result = fast.update(pts, labels, n_iter=20000, tol=1e-9, accelerate=True)
    assert slow_result.converged and fast_result.converged
    assert fast_result.iterations < slow_result.iterations / 3
    np.testing.assert_allclose(fast.mean, plain.mean, atol=1e-6)
    np.testing.assert_allclose(fast.predict_mean(queries), plain.predict_mean(queries), atol=1e-7)
    assert fast_result.bound == pytest.approx(slow_result.bound, abs=1e-6)


def test_accelerated_em_never_ends_below_plain_em_on_the_bound():
    queries = grid(7)
    pts, labels = ensemble_data(np.random.default_rng(12), queries, members=8)
    for budget in (3, 7, 30):
        plain, fast = SBHM(queries), SBHM(queries)
        bound_plain = plain.update(pts, labels, n_iter=budget).bound
        bound_fast = fast.update(pts, labels, n_iter=budget, accelerate=True).bound
        assert bound_fast >= bound_plain - 1e-6


def test_em_presets_keep_the_papers_setting():
    from bro_console.core.sbhm import EM_PRESETS, EMSettings

    assert EM_PRESETS["paper"] == EMSettings(prior_variance=1e4, max_iterations=20, tol=None, accelerate=False)
    with pytest.raises(ValueError, match="prior_variance"):
        EMSettings(prior_variance=0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_data_and_weight_space_solvers_agree_on_random_problems(seed):
    """The two exact forms of the E+M step on random grids, priors, label noise and a sequential second update."""
    rng = np.random.default_rng(seed)
    queries = grid(int(rng.integers(5, 9)), spacing=float(rng.uniform(0.003, 0.006)))
    prior = float(10.0 ** rng.uniform(-1, 4))
    maps = {name: SBHM(queries, prior_variance=prior) for name in ("data", "weight")}
    for _ in range(2):
        pts, labels = ensemble_data(rng, queries, members=int(rng.integers(1, 6)), visible=float(rng.uniform(0.3, 0.9)))
        results = {name: sbhm.update(pts, labels, n_iter=15, solver=name) for name, sbhm in maps.items()}
    np.testing.assert_allclose(maps["data"].mean, maps["weight"].mean, rtol=1e-6, atol=1e-6 * np.abs(maps["weight"].mean).max())
    np.testing.assert_allclose(maps["data"].predict_mean(queries), maps["weight"].predict_mean(queries), atol=1e-9)
    np.testing.assert_allclose(maps["data"].predict_std(queries), maps["weight"].predict_std(queries), atol=1e-9)
    np.testing.assert_allclose(results["data"].elbo, results["weight"].elbo, rtol=1e-8)
    with pytest.raises(ValueError, match="solver"):
        maps["data"].update(pts, labels, solver="sparse")
