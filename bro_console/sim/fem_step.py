"""Largest inversion-free step for a tet mesh (the line-search cap of the quasi-static solver).

Along x + a dx the edge matrix of a tet is Ds + a dDs, so its signed volume is the cubic
det(Ds + a dDs) = det(Ds) (1 + c1 a + c2 a^2 + c3 a^3). The first positive root over all tets is the
largest step that keeps every J > 0. Each cubic is split at its critical points into monotone pieces
and the first piece that reaches zero is bisected: robust for repeated roots and vanishing leading
coefficients, which companion-matrix eigenvalues are not.
"""

from __future__ import annotations

import numba
import numpy as np

_BISECTIONS = 60


@numba.njit(cache=True, inline="always")
def _cubic(c1: float, c2: float, c3: float, a: float) -> float:
    return 1.0 + a * (c1 + a * (c2 + a * c3))


@numba.njit(cache=True)
def _first_root(c1: float, c2: float, c3: float, limit: float) -> float:
    """Smallest a in (0, limit] with 1 + c1 a + c2 a^2 + c3 a^3 <= 0, or inf."""
    breaks = np.empty(4)
    breaks[0] = 0.0
    count = 1
    if c3 != 0.0:
        disc = c2 * c2 - 3.0 * c1 * c3
        if disc >= 0.0:
            r = np.sqrt(disc)
            lo, hi = (-c2 - r) / (3.0 * c3), (-c2 + r) / (3.0 * c3)
            if lo > hi:
                lo, hi = hi, lo
            for a in (lo, hi):
                if 0.0 < a < limit:
                    breaks[count] = a
                    count += 1
    elif c2 != 0.0:
        a = -c1 / (2.0 * c2)
        if 0.0 < a < limit:
            breaks[count] = a
            count += 1
    breaks[count] = limit
    count += 1
    for k in range(count - 1):
        lo, hi = breaks[k], breaks[k + 1]
        if _cubic(c1, c2, c3, hi) <= 0.0:  # p(lo) > 0 and p is monotone on [lo, hi]
            for _ in range(_BISECTIONS):
                mid = 0.5 * (lo + hi)
                if _cubic(c1, c2, c3, mid) > 0.0:
                    lo = mid
                else:
                    hi = mid
            return lo
    return np.inf


@numba.njit(cache=True)
def _triple(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    return (
        a[0] * (b[1] * c[2] - b[2] * c[1])
        + a[1] * (b[2] * c[0] - b[0] * c[2])
        + a[2] * (b[0] * c[1] - b[1] * c[0])
    )


@numba.njit(cache=True)
def _max_step_kernel(x: np.ndarray, dx: np.ndarray, tets: np.ndarray, limit: float) -> float:
    best = np.inf
    a = np.empty((3, 3))
    b = np.empty((3, 3))
    for t in range(tets.shape[0]):
        n0 = tets[t, 0]
        for k in range(3):
            nk = tets[t, k + 1]
            for i in range(3):
                a[k, i] = x[nk, i] - x[n0, i]
                b[k, i] = dx[nk, i] - dx[n0, i]
        c0 = _triple(a[0], a[1], a[2])
        c1 = (_triple(b[0], a[1], a[2]) + _triple(a[0], b[1], a[2]) + _triple(a[0], a[1], b[2])) / c0
        c2 = (_triple(a[0], b[1], b[2]) + _triple(b[0], a[1], b[2]) + _triple(b[0], b[1], a[2])) / c0
        c3 = _triple(b[0], b[1], b[2]) / c0
        reach = min(limit, best)
        if abs(c1) * reach + abs(c2) * reach * reach + abs(c3) * reach**3 < 1.0:
            continue  # |c1 a + c2 a^2 + c3 a^3| < 1 on [0, reach]: no root there
        best = min(best, _first_root(c1, c2, c3, reach))
    return best


def max_feasible_step(positions: np.ndarray, step: np.ndarray, tets: np.ndarray, limit: float) -> float:
    """Largest a in (0, limit] keeping every tet's det > 0 along positions + a step, or inf if > limit.

    Args:
        positions: (V, 3) float64 current node positions, every tet positively oriented.
        step: (V, 3) float64 search direction.
        tets: (T, 4) int64 node indices.
        limit: the largest step of interest (> 0).
    """
    return float(_max_step_kernel(positions, step, tets, float(limit)))
