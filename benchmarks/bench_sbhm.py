"""SBHM update and predict side by side: the solvers of ``SBHM.update``, the previous data-space form, the
sparsity a sparse Cholesky would have to exploit, and peak memory (issue 25).

Run: ``python benchmarks/bench_sbhm.py [--grids 30,50,70] [--members 20] [--threads 1]``.

For each G x G query grid (5 mm, hinges = queries, d = G^2 + 1), N_e ensemble members label 70 % of the
points (u distinct points). Printed per grid, all in this run:
- ``SBHM.update`` at 20 EM iterations with ``solver="data"`` (what "auto" picks here: (2/3) u^3 per iteration),
  ``solver="weight"`` (the d x d reference, 2 u d^2 + d^3 / 3) and the data-space form before issue 25
  (``previous_data_space``, (4/3) u^3: "today's dense update" of the issue), with the largest differences in
  posterior mean p and exact std against the weight-space reference. Above ``--reference-max-grid`` the
  reference and the previous form run ``--short-iterations`` iterations and their 20-iteration time is
  extrapolated (said so in the output); the differences are then taken at that iteration count.
- ``predict``: the exact marginal moments (``SBHM.predictive_moments``, no covariance) and the Monte-Carlo
  N x N covariance (500 draws) the record keeps.
- peak memory (tracemalloc: numpy's buffers, not BLAS workspace) of each.
- sparsity: the RBF truncated at exp(-gamma r^2) < 1e-6 (r = 3.7 cm), nonzeros per feature row, the density
  of the precision Phi^T Phi and of its Cholesky factor under a fill-reducing order (SuperLU, minimum degree
  on A + A^T): what an exact sparse solver could save.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.linalg import cholesky, solve_triangular

from bro_console.core.sbhm import SBHM, jaakkola_lambda

TRUNCATION = 1e-6


def grid(n: int) -> np.ndarray:
    g = (np.arange(n) - (n - 1) / 2) * 0.005
    return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


def previous_data_space(sbhm: SBHM, points: np.ndarray, labels: np.ndarray, n_iter: int) -> np.ndarray:
    """The data-space EM as it was before issue 25 (X = L_M^-1 W^1/2 K every iteration: (4/3) u^3); returns
    Phi m at the distinct points after ``n_iter`` iterations from a fresh map (prior S_0 = sigma I)."""
    unique, inverse = np.unique(points, axis=0, return_inverse=True)
    counts = np.bincount(inverse.reshape(-1)).astype(float)
    ones = np.bincount(inverse.reshape(-1), weights=labels)
    phi = sbhm.features(unique)
    kernel = sbhm.prior_variance * phi @ phi.T
    k_rhs = kernel @ np.zeros(len(unique)) + sbhm.prior_variance * phi @ (phi.T @ (ones - 0.5 * counts))
    kernel_diag = np.diag(kernel).copy()
    xi = np.zeros(len(unique))
    for _ in range(n_iter):
        root = np.sqrt(2.0 * counts * jaakkola_lambda(xi))
        chol = cholesky(np.eye(len(unique)) + root[:, None] * kernel * root[None, :], lower=True, check_finite=False)
        x = solve_triangular(chol, root[:, None] * kernel, lower=True, check_finite=False)
        y = solve_triangular(chol, root * k_rhs, lower=True, check_finite=False)
        mean = k_rhs - x.T @ y
        xi = np.sqrt(np.maximum(kernel_diag - np.einsum("ij,ij->j", x, x), 0.0) + mean**2)
    return mean


def measured(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    """(result, seconds, peak MB of numpy buffers)."""
    tracemalloc.start()
    start = time.perf_counter()
    result = fn()
    seconds = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return result, seconds, peak


def sparsity(queries: np.ndarray, gamma: float = 1e4) -> str:
    from scipy import sparse
    from scipy.sparse.linalg import splu

    radius = np.sqrt(np.log(1.0 / TRUNCATION) / gamma)
    phi = SBHM(queries, gamma=gamma).features(queries)[:, 1:]
    phi[phi < TRUNCATION] = 0.0
    features = sparse.csc_matrix(phi)
    precision = (features.T @ features + sparse.identity(len(queries))).tocsc()
    d = len(queries)
    line = (f"  sparsity at exp(-gamma r^2) < {TRUNCATION:g} (r = {radius * 100:.1f} cm): {features.nnz / d:.0f} "
            f"features per row, precision {precision.nnz / d**2:.1%} dense")
    if d <= 2600:
        factor = splu(precision, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        line += f", its factor under minimum degree {factor.L.nnz / (d * (d + 1) / 2):.1%} of a dense triangle"
    return line


def bench(grid_size: int, members: int, reference_max_grid: int, short_iterations: int) -> None:
    rng = np.random.default_rng(0)
    queries = grid(grid_size)
    visible = rng.random(len(queries)) < 0.7
    points = np.repeat(queries[visible], members, axis=0)
    labels = (rng.random(len(points)) < 0.3).astype(float)
    d, u = len(queries) + 1, int(visible.sum())
    short = grid_size > reference_max_grid
    ref_iters = short_iterations if short else 20
    scale = 20 / ref_iters

    def fitted(solver: str, n_iter: int) -> SBHM:
        sbhm = SBHM(queries)
        sbhm.update(points, labels, n_iter=n_iter, solver=solver)
        return sbhm

    data, data_s, data_mb = measured(lambda: fitted("data", 20))
    reference, ref_s, ref_mb = measured(lambda: fitted("weight", ref_iters))
    previous, previous_s, previous_mb = measured(lambda: previous_data_space(SBHM(queries), points, labels, ref_iters))
    compared = data if not short else fitted("data", ref_iters)
    p_diff = np.abs(compared.predict_mean(queries) - reference.predict_mean(queries)).max()
    std_diff = np.abs(compared.predict_std(queries) - reference.predict_std(queries)).max()
    seen = np.unique(points, axis=0)
    latent_diff = np.abs(compared.features(seen) @ compared.mean - previous).max()
    data.predictive_moments(queries[:2])  # one-off: scipy.stats import and the fixed Sobol points
    moments, moments_s, moments_mb = measured(lambda: data.predictive_moments(queries))
    _, mc_s, mc_mb = measured(lambda: data.predict(queries, n_samples=500, rng=np.random.default_rng(1)))
    note = f" ({ref_iters} iterations run, x{scale:g})" if short else ""
    print(
        f"grid {grid_size}x{grid_size} (d={d}, {len(points)} labels at u={u} points):\n"
        f"  update, 20 EM iterations: data space {data_s:7.2f} s ({data_mb:5.0f} MB) | weight-space reference "
        f"{ref_s * scale:7.2f} s{note} ({ref_mb:5.0f} MB) | previous data-space form {previous_s * scale:7.2f} s{note} "
        f"({previous_mb:5.0f} MB) -> {previous_s * scale / data_s:.2f}x faster than the previous form\n"
        f"  data space vs the weight-space reference: max |p diff| {p_diff:.1e}, max |std diff| {std_diff:.1e}; "
        f"vs the previous form: max |Phi m diff| {latent_diff:.1e}\n"
        f"  predict: exact marginal moments {moments_s:6.2f} s ({moments_mb:5.0f} MB) | Monte-Carlo {len(queries)}^2 "
        f"covariance, 500 draws {mc_s:6.2f} s ({mc_mb:5.0f} MB)"
    )
    print(sparsity(queries))
    del moments


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grids", default="30,50,70")
    parser.add_argument("--members", type=int, default=20)
    parser.add_argument("--reference-max-grid", type=int, default=50,
                        help="larger grids run the reference and the previous form for --short-iterations only")
    parser.add_argument("--short-iterations", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None,
                        help="BLAS threads (default: the library's); 1 is far steadier on a loaded machine")
    args = parser.parse_args()
    if args.threads is not None:
        from threadpoolctl import threadpool_limits

        threadpool_limits(args.threads)
    for g in (int(v) for v in args.grids.split(",")):
        bench(g, args.members, args.reference_max_grid, args.short_iterations)


if __name__ == "__main__":
    main()
