"""SBHM update and predict, the exact dense solver and the windowed (local) one side by side (issue 25).

Run: ``python benchmarks/bench_sbhm.py [--grids 30,50,70] [--fine-grids 69] [--members 20] [--threads 1]``.

For each G x G query grid (5 mm, hinges = queries, d = G^2 + 1), N_e ensemble members label 70 % of the
points (u distinct points; labels 1 with probability 0.3). Printed per grid, all in this run:
- ``SBHM.update`` at 20 EM iterations (the paper's method) from a fresh map, with ``solver="data"`` (the exact
  dense form "auto" took before issue 25: a u x u Cholesky per iteration) and ``solver="local"`` (the
  windowed E-step, ``--tile``/``--halo``), and the speed-up.
- the largest differences of the local map against the dense one over the grid: posterior mean p
  (``predict_mean``), exact std of f (``predict_std``), and nEI's sigma_hat^2 (``difference_variance``).
- ``predictive_moments`` (every acquisition's moments, nEI's difference variance included) of each map, and
  the dense map's Monte-Carlo N x N covariance (500 draws) that the loop records for small grids.
- peak memory of each (tracemalloc: numpy's buffers, not BLAS workspace), from a second run: the times are
  of an untraced run (tracing every allocation slows the local solver's many small ones by about 40 %), after
  a warm-up of both solvers on a small grid (one-off imports and first calls stay out of the timings).
Above ``--dense-max-grid`` the dense update runs 1 and ``--short-iterations`` iterations and its 20-iteration time
is extrapolated from the two (set-up plus 20 times the time per iteration; said so); the differences are then
taken between both solvers at ``--short-iterations``.

``--fine-grids`` (default 69: the 15 cm BOX with its 1 cm margins on a 2.5 mm grid, ``--fine-spacing``) runs
the solvers on a grid finer than the RBF, 20 EM iterations each, all in this run: the exact data-space
form, the spectral one (:mod:`bro_console.core.sbhm_spectral`, default settings: exact mean, block covariance),
the spectral one with every kept mode in its dense block (``covariance_tol=None``: the exact posterior of the
truncated model) and, under a prior variance of at most 1, the local one; each against the exact map (p, std, nEI's sigma_hat) with update, moments and
peak memory. Its labels are a disc pattern (six 1 cm discs, 10 % of labels flipped) with an occluded band.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np

from bro_console.core.sbhm import PredictiveMoments, SBHM
from bro_console.core.sbhm_local import LocalSettings
from bro_console.core.sbhm_spectral import SpectralSettings


def grid(n: int, spacing: float = 0.005) -> np.ndarray:
    g = (np.arange(n) - (n - 1) / 2) * spacing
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


def every_moment(sbhm: SBHM, queries: np.ndarray) -> PredictiveMoments:
    """``predictive_moments`` with nEI's difference variance, which is otherwise computed on first read."""
    moments = sbhm.predictive_moments(queries)
    moments.difference_variance  # noqa: B018 (the read computes it)
    return moments


def warm_up(local: LocalSettings) -> None:
    """Both solvers and the moments once on a small grid, so no grid's timings carry one-off costs."""
    rng = np.random.default_rng(1)
    queries = grid(12)
    points = np.repeat(queries, 3, axis=0)
    labels = (rng.random(len(points)) < 0.3).astype(float)
    for solver in ("data", "local"):
        sbhm = SBHM(queries, prior_variance=1.0)
        sbhm.update(points, labels, n_iter=2, solver=solver, local_settings=local)
        every_moment(sbhm, queries)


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
    dense_moments, dense_moments_s, dense_moments_mb = measured(lambda: every_moment(dense, queries))
    _, mc_s, mc_mb = measured(lambda: dense.predict(queries, n_samples=500, rng=np.random.default_rng(1)))
    local_moments, local_moments_s, local_moments_mb = measured(lambda: every_moment(windowed, queries))
    if short:
        dense_moments_cmp, local_moments_cmp = dense_moments, every_moment(compared, queries)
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


def bench_fine(grid_size: int, spacing: float, members: int, prior_variance: float) -> None:
    """The exact, spectral and (sigma <= 1) local solvers at 20 EM iterations on a fine grid, side by side."""
    rng = np.random.default_rng(0)
    queries = grid(grid_size, spacing)
    centres = rng.uniform(-0.3, 0.3, (6, 2)) * grid_size * spacing
    attached = (np.linalg.norm(queries[:, None] - centres[None], axis=2) < 0.01).any(axis=1)
    visible = ~((queries[:, 1] > 0.0) & (queries[:, 1] < 0.12 * grid_size * spacing))
    points = np.repeat(queries[visible], members, axis=0)
    labels = (np.repeat(attached[visible], members) ^ (rng.random(len(points)) < 0.1)).astype(float)

    whole_block = SpectralSettings(covariance_tol=None)
    runs = {"data": ("data", None), "spectral": ("spectral", SpectralSettings()),
            "spectral (one block)": ("spectral", whole_block)}
    if prior_variance <= 1.0:
        runs["local"] = ("local", None)

    def fitted(solver: str, settings: SpectralSettings | None) -> SBHM:
        sbhm = SBHM(queries, prior_variance=prior_variance)
        sbhm.update(points, labels, n_iter=20, solver=solver, spectral_settings=settings)
        return sbhm

    lines = []
    for name, (solver, settings) in runs.items():
        sbhm, update_s, update_mb = measured(lambda: fitted(solver, settings))
        sbhm.predictive_moments(queries[:2])  # one-off: the dense map's factor, built on first use
        moments, moments_s, moments_mb = measured(lambda: every_moment(sbhm, queries))
        lines.append((name, update_s, update_mb, moments_s, moments_mb, moments))
        if name == "spectral":
            basis = sbhm.spectral_basis(SpectralSettings())
    exact = lines[0][5]
    print(f"fine grid {grid_size}x{grid_size} at {spacing * 1000:g} mm (d={len(queries) + 1}, spectral d'={basis.dim} "
          f"with a dense block of {basis.dense_dim}; one block: all {basis.dim} dense), {len(points)} labels at "
          f"u={int(visible.sum())} points, prior variance {prior_variance:g}, 20 EM iterations:")
    for solver, update_s, update_mb, moments_s, moments_mb, moments in lines:
        against = "" if solver == "data" else (
            f" | vs exact: max |p diff| {np.abs(moments.mu - exact.mu).max():.1e}, max |std diff| "
            f"{np.abs(moments.std - exact.std).max():.1e}, max |sigma_hat diff| "
            f"{np.abs(np.sqrt(moments.difference_variance) - np.sqrt(exact.difference_variance)).max():.1e}, "
            f"best point {'same' if moments.best_index == exact.best_index else 'differs'}, update "
            f"{lines[0][1] / update_s:.1f}x faster")
        print(f"  {solver:20s} update {update_s:7.2f} s ({update_mb:5.0f} MB), moments {moments_s:5.2f} s "
              f"({moments_mb:5.0f} MB){against}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grids", default="30,50,70", help="5 mm grids (hinges = queries); '' for none")
    parser.add_argument("--fine-grids", default="69", help="grids at --fine-spacing; '' for none")
    parser.add_argument("--fine-spacing", type=float, default=0.0025, help="metres")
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
    sigmas = [float(v) for v in args.prior_variances.split(",")]
    for g in (int(v) for v in args.grids.split(",") if v):
        for sigma in sigmas:
            bench(g, args.members, args.dense_max_grid, args.short_iterations, LocalSettings(args.tile, args.halo),
                  sigma)
    for g in (int(v) for v in args.fine_grids.split(",") if v):
        for sigma in sigmas:
            bench_fine(g, args.fine_spacing, args.members, sigma)


if __name__ == "__main__":
    main()
