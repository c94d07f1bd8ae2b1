"""SBHM update and predict timings, side by side with a naive per-observation implementation.

Run: ``python benchmarks/bench_sbhm.py [--grids 30,40] [--members 20]``.

For each G x G query grid (5 mm, hinges = queries, d = G^2 + 1), N_e ensemble members label 70 % of the
points. Printed per grid:
- ``SBHM.update`` time at 20 EM iterations;
- the ratio to a naive implementation (one feature row per observation, explicit inverse), both run at
  the same small number of iterations in this run (the naive one takes minutes at 20);
- flops of one EM iteration against this machine's measured dense matrix-multiply rate: the ratio says
  how close the update is to the BLAS bound. With u distinct points and d weights the iteration costs
  (4/3) u^3 in the data-space form (u < d) and 2 u d^2 + d^3 / 3 in the weight-space form; the one-off
  set-up (2 u d^2 + u^2 d) and final posterior (u d^2 + d^3 / 3) are included, spread over 20 iterations;
- ``predict`` time (500 Monte-Carlo draws, full N x N covariance).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bro_console.core.sbhm import SBHM, jaakkola_lambda


def grid(n: int) -> np.ndarray:
    g = (np.arange(n) - (n - 1) / 2) * 0.005
    return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


def naive_update(sbhm: SBHM, points: np.ndarray, labels: np.ndarray, n_iter: int) -> np.ndarray:
    """Per-observation rows, explicit inverse of the precision (the textbook transcription)."""
    phi = sbhm.features(points)
    prior_precision = sbhm.precision
    rhs = prior_precision @ sbhm.mean + phi.T @ (labels - 0.5)
    xi = np.zeros(len(labels))
    for _ in range(n_iter):
        precision = prior_precision + 2.0 * (phi * jaakkola_lambda(xi)[:, None]).T @ phi
        covariance = np.linalg.inv(precision)
        mean = covariance @ rhs
        xi = np.sqrt(np.einsum("ij,ij->i", phi @ covariance, phi) + (phi @ mean) ** 2)
    return mean


def matmul_rate(n: int = 1500, repeats: int = 3) -> float:
    a = np.random.default_rng(0).standard_normal((n, n))
    a @ a
    best = min(_timed(lambda: a @ a) for _ in range(repeats))
    return 2 * n**3 / best


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench(grid_size: int, members: int, rate: float, naive_iters: int) -> None:
    rng = np.random.default_rng(0)
    queries = grid(grid_size)
    visible = rng.random(len(queries)) < 0.7
    points = np.repeat(queries[visible], members, axis=0)
    labels = (rng.random(len(points)) < 0.3).astype(float)
    d, u = len(queries) + 1, int(visible.sum())

    ours_20 = _timed(lambda: SBHM(queries).update(points, labels, n_iter=20))
    ours_k = _timed(lambda: SBHM(queries).update(points, labels, n_iter=naive_iters))
    naive_k = _timed(lambda: naive_update(SBHM(queries), points, labels, naive_iters))
    fitted = SBHM(queries)
    fitted.update(points, labels)
    predict_s = _timed(lambda: fitted.predict(queries, n_samples=500, rng=np.random.default_rng(1)))
    per_iteration = 4 / 3 * u**3 if u < d else 2 * u * d**2 + d**3 / 3
    once = (2 * u * d**2 + u**2 * d if u < d else 0) + u * d**2 + d**3 / 3
    flops = per_iteration + once / 20
    bound_s = flops / rate
    per_iter = ours_20 / 20
    print(
        f"grid {grid_size}x{grid_size} (d={d}, {len(points)} labels at {u} points):\n"
        f"  SBHM.update 20 EM iterations  {ours_20:8.3f} s  ({per_iter * 1e3:.1f} ms/iteration)\n"
        f"  naive per-row, {naive_iters} iterations   {naive_k:8.3f} s  vs ours {ours_k:.3f} s  -> {naive_k / ours_k:.1f}x faster\n"
        f"  one EM iteration (amortised): {flops / 1e9:.2f} GFLOP, BLAS bound {bound_s * 1e3:.1f} ms -> {per_iter / bound_s:.2f}x the bound\n"
        f"  predict (500 draws, {len(queries)}x{len(queries)} covariance) {predict_s:.3f} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grids", default="30,40")
    parser.add_argument("--members", type=int, default=20)
    parser.add_argument("--naive-iters", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None,
                        help="BLAS threads (default: the library's); 1 is far steadier on a loaded machine")
    args = parser.parse_args()
    if args.threads is not None:
        from threadpoolctl import threadpool_limits

        threadpool_limits(args.threads)
    rate = matmul_rate()
    print(f"dense matmul rate on this machine: {rate / 1e9:.1f} GFLOP/s")
    for g in (int(v) for v in args.grids.split(",")):
        bench(g, args.members, rate, args.naive_iters)


if __name__ == "__main__":
    main()
