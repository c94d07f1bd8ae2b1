"""Incision candidates (paper Sec. "Robotic Attachment Point Incision", SPEC section 4).

A non-occluded query point q is an incision candidate if at least ``fraction`` of its K nearest query
points (q itself included, as the nearest) have p(y = 1 | x) > ``threshold``. Simulation preset
K = 15, threshold 0.9, fraction 0.5; real-world preset threshold 0.83, fraction 0.41.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class IncisionRule:
    """Parameters of the neighbourhood rule.

    Attributes:
        threshold: confidence p(y=1) a neighbour must exceed.
        fraction: share of the K neighbours that must exceed it (inclusive: count >= fraction K).
        k: neighbourhood size K (the point itself counts as its nearest neighbour).
    """

    threshold: float
    fraction: float
    k: int = 15


SIMULATION = IncisionRule(threshold=0.9, fraction=0.5, k=15)
REAL_WORLD = IncisionRule(threshold=0.83, fraction=0.41, k=15)
PRESETS = {"simulation": SIMULATION, "real-world": REAL_WORLD}


def incision_candidates(
    query_points: np.ndarray,
    p_attached: np.ndarray,
    visible: np.ndarray,
    k: int = 15,
    threshold: float = 0.9,
    fraction: float = 0.5,
) -> np.ndarray:
    """Boolean mask of incision candidates.

    Args:
        query_points: (N, 2) or (N, 3) float64, metres, scene frame (z is ignored: neighbours on S).
        p_attached: (N,) posterior p(y=1 | q) (the SBHM's mu_f).
        visible: (N,) bool, True where the query point is not occluded.
        k: neighbourhood size K (clipped to N).
        threshold: confidence threshold (0.9 simulation, 0.83 real world).
        fraction: required share of confident neighbours (0.5 simulation, 0.41 real world).

    Returns:
        (N,) bool mask; True = candidate.
    """
    points = np.asarray(query_points, dtype=np.float64)
    p = np.asarray(p_attached, dtype=np.float64)
    vis = np.asarray(visible, dtype=bool)
    if points.ndim != 2 or points.shape[1] not in (2, 3) or points.shape[0] == 0:
        raise ValueError(f"query_points must have shape (N, 2) or (N, 3), got {points.shape}")
    n = points.shape[0]
    if p.shape != (n,) or vis.shape != (n,):
        raise ValueError(f"p_attached and visible must have shape ({n},), got {p.shape} and {vis.shape}")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(p))):
        raise ValueError("query_points and p_attached must be finite")
    if k < 1 or not (0.0 < fraction <= 1.0) or not (0.0 <= threshold < 1.0):
        raise ValueError(f"need k >= 1, 0 < fraction <= 1, 0 <= threshold < 1; got {k}, {fraction}, {threshold}")
    k = min(int(k), n)
    _, neighbours = cKDTree(points[:, :2]).query(points[:, :2], k=k)
    neighbours = np.asarray(neighbours).reshape(n, k)
    confident = (p > threshold)[neighbours].sum(axis=1)
    # Compare counts, not ratios, so 0.5 * 15 = 7.5 needs 8 without float surprises.
    needed = int(np.ceil(fraction * k - 1e-9))
    return vis & (confident >= needed)


def candidates_with_rule(
    query_points: np.ndarray, p_attached: np.ndarray, visible: np.ndarray, rule: IncisionRule
) -> np.ndarray:
    """:func:`incision_candidates` with the parameters of a named :class:`IncisionRule`."""
    return incision_candidates(query_points, p_attached, visible, rule.k, rule.threshold, rule.fraction)
