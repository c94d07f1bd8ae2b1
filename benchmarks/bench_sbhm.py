"""SBHM update and predict, the exact dense solver and the windowed (local) one side by side (issue 25).

Run: ``python benchmarks/bench_sbhm.py [--grids 30,50,70] [--members 20] [--threads 1]``.

For each G x G query grid (5 mm, hinges = queries, d = G^2 + 1), N_e ensemble members label 70 % of the
points (u distinct points; labels 1 with probability 0.3). Printed per grid, all in this run:
- ``SBHM.update`` at 20 EM iterations (the paper's method) from a fresh map, with ``solver="data"`` (the exact
  dense form "auto" took before issue 25: a u x u Cholesky per iteration) and ``solver="local"`` (the
  windowed E-step, ``--tile``/``--halo``), and the speed-up.
- the largest differences of the local map against the dense one over the grid: posterior mean p
  (``predict_mean``), exact std of f (``predict_std``), and nEI's sigma_hat^2 (``difference_variance``).
- ``predictive_moments`` (every acquisition's moments) of each map, and the dense map's Monte-Carlo
  N x N covariance (500 draws) that the loop records for small grids.
- peak memory of each (tracemalloc: numpy's buffers, not BLAS workspace), from a second run: the times are
  of an untraced run (tracing every allocation slows the local solver's many small ones by about 40 %), after
  a warm-up of both solvers on a small grid (one-off imports and first calls stay out of the timings).
Above ``--dense-max-grid`` the dense update runs 1 and ``--short-iterations`` iterations and its 20-iteration time
is extrapolated from the two (set-up plus 20 times the time per iteration; said so); the differences are then
taken between both solvers at ``--short-iterations``.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np

from bro_console.core.sbhm import SBHM
from bro_console.core.sbhm_local import LocalSettings


def grid(n: int) -> np.ndarray:
    g = (np.arange(n) - (n - 1) / 2) * 0.005
    return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """(result, CPU seconds of this process). CPU time, not wall time: with one BLAS thread it is the work
    done, whatever else shares the machine."""
    start = time.process_time()
    result = fn()
    return result, time.process_time() - start


def measured(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    """(result, CPU seconds, peak MB of numpy buffers): the time of one untraced run, the peak of a second,
    traced one."""
    result, seconds = timed(fn)
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return result, seconds, peak


def warm_up(local: LocalSettings) -> None:
    """Both solvers and the moments once on a small grid, so no grid's timings carry one-off costs."""
    rng = np.random.default_rng(1)
    queries = grid(12)
    points = np.repeat(queries, 3, axis=0)
    labels = (rng.random(len(points)) < 0.3).astype(float)
    for solver in ("data", "local"):
        sbhm = SBHM(queries, prior_variance=1.0)
        sbhm.update(points, labels, n_iter=2, solver=solver, local_settings=local)
        sbhm.predictive_moments(queries)


def bench(grid_size: int, members: int, dense_max_grid: int, short_iterations: int, local: LocalSettings,
          prior_variance: float) -> None:
    rng = np.random.default_rng(0)
    queries = grid(grid_size)
    visible = rng.random(len(queries)) < 0.7
    points = np.repeat(queries[visible], members, axis=0)
    labels = (rng.random(len(points)) < 0.3).astype(float)
    d, u = len(queries) + 1, int(visible.sum())
    short = grid_size > dense_max_grid
    dense_iters = short_iterations if short else 20

    def fitted(solver: str, n_iter: int) -> SBHM:
        sbhm = SBHM(queries, prior_variance=prior_variance)
        sbhm.update(points, labels, n_iter=n_iter, solver=solver, local_settings=local)
        return sbhm

    windowed, local_s, local_mb = measured(lambda: fitted("local", 20))
    dense, dense_s, dense_mb = measured(lambda: fitted("data", dense_iters))
    if short:  # set-up + 20 iterations, from the times of 1 and dense_iters iterations
        one_s = timed(lambda: fitted("data", 1))[1]
        dense_s = one_s + (20 - 1) * (dense_s - one_s) / (dense_iters - 1)
    compared = windowed if not short else fitted("local", dense_iters)
    dense.predictive_moments(queries[:2])  # one-off: the dense map's precision and factor, built on first use
    dense_moments, dense_moments_s, dense_moments_mb = measured(lambda: dense.predictive_moments(queries))
    _, mc_s, mc_mb = measured(lambda: dense.predict(queries, n_samples=500, rng=np.random.default_rng(1)))
    local_moments, local_moments_s, local_moments_mb = measured(lambda: windowed.predictive_moments(queries))
    if short:
        dense_moments_cmp, local_moments_cmp = dense_moments, compared.predictive_moments(queries)
    else:
        dense_moments_cmp, local_moments_cmp = dense_moments, local_moments
    p_diff = np.abs(local_moments_cmp.mu - dense_moments_cmp.mu).max()
    std_diff = np.abs(local_moments_cmp.std - dense_moments_cmp.std).max()
    nei_diff = np.abs(np.sqrt(local_moments_cmp.difference_variance)
                      - np.sqrt(dense_moments_cmp.difference_variance)).max()
    note = f" (from 1 and {dense_iters} iterations)" if short else ""
    print(
        f"grid {grid_size}x{grid_size} (d={d}, {len(points)} labels at u={u} points), prior variance "
        f"{prior_variance:g}, tile {local.tile_m * 100:g} cm, halo {local.halo_m * 100:g} cm:\n"
        f"  update, 20 EM iterations: dense (data space) {dense_s:7.2f} s{note} ({dense_mb:5.0f} MB) | local "
        f"{local_s:6.2f} s ({local_mb:5.0f} MB) -> {dense_s / local_s:.1f}x\n"
        f"  local vs dense{' at ' + str(dense_iters) + ' iterations' if short else ''}: max |p diff| {p_diff:.1e}, "
        f"max |std diff| {std_diff:.1e}, max |sigma_hat diff| (nEI) {nei_diff:.1e}; best point "
        f"{'same' if local_moments_cmp.best_index == dense_moments_cmp.best_index else 'differs'}\n"
        f"  predict: dense exact moments {dense_moments_s:6.2f} s ({dense_moments_mb:5.0f} MB), dense Monte-Carlo "
        f"{len(queries)}^2 covariance (500 draws) {mc_s:6.2f} s ({mc_mb:5.0f} MB) | local moments "
        f"{local_moments_s:6.2f} s ({local_moments_mb:5.0f} MB)",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grids", default="30,50,70")
    parser.add_argument("--members", type=int, default=20)
    parser.add_argument("--tile", type=float, default=LocalSettings().tile_m, help="local tile side, metres")
    parser.add_argument("--halo", type=float, default=LocalSettings().halo_m, help="local halo, metres")
    parser.add_argument("--prior-variances", default="1e4,1",
                        help="prior variances sigma to run (1e4: the paper's preset, 1: the converged preset's)")
    parser.add_argument("--dense-max-grid", type=int, default=50,
                        help="larger grids run the dense update for --short-iterations only")
    parser.add_argument("--short-iterations", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None,
                        help="BLAS threads (default: the library's); 1 is far steadier on a loaded machine")
    args = parser.parse_args()
    if args.threads is not None:
        from threadpoolctl import threadpool_limits

        threadpool_limits(args.threads)
    warm_up(LocalSettings(args.tile, args.halo))
    for g in (int(v) for v in args.grids.split(",")):
        for sigma in (float(v) for v in args.prior_variances.split(",")):
            bench(g, args.members, args.dense_max_grid, args.short_iterations, LocalSettings(args.tile, args.halo),
                  sigma)


if __name__ == "__main__":
    main()
