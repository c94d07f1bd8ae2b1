"""The SBHM dataset D built from the ensemble's class probabilities (SPEC section 3, paper eq. for D).

    occluded(q) = (1/N_e) sum_j mu_theta_j(q, P)[occluded] > 0.5
    D = {(q, y) | q not occluded, y = argmax_c mu_theta_j(q, P), j = 1..N_e}

Our reading of the paper's open point: a member whose argmax at a kept (non-occluded) point is class 2
("occluded") contributes no label there, so D holds only binary labels y in {0 not attached,
1 attached} and a kept point can have fewer than N_e labels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.perception.model import ATTACHED, N_CLASSES, OCCLUDED


@dataclass(frozen=True)
class Observations:
    """One time step's classifier output, ready for ``SBHM.update``.

    Attributes:
        occluded: (N,) bool, ensemble-mean p(occluded) > 0.5 (these query points are not in D).
        mean_proba: (N, 3) float64, ensemble-mean class probabilities.
        points: (N_D, 3) float64, metres, scene frame: the query point of each entry of D.
        labels: (N_D,) int64 in {0, 1}: the member's argmax class.
        query_index: (N_D,) int64, index of each entry's query point in Q.
        member: (N_D,) int64, index of the member that gave each label.
        attached_votes: (N,) int64, labels equal to 1 at each query point (0 where occluded).
        votes: (N,) int64, labels at each query point (the per-point aggregation of D, SPEC section 2).
    """

    occluded: np.ndarray
    mean_proba: np.ndarray
    points: np.ndarray
    labels: np.ndarray
    query_index: np.ndarray
    member: np.ndarray
    attached_votes: np.ndarray
    votes: np.ndarray

    @property
    def visible(self) -> np.ndarray:
        """(N,) bool, the complement of ``occluded``."""
        return ~self.occluded


def observations(probs: np.ndarray, query_points: np.ndarray) -> Observations:
    """Build the occlusion mask and D.

    Args:
        probs: (N_e, N, 3) class probabilities of every member (rows on the last axis sum to 1).
        query_points: (N, 3) float, metres, scene frame.

    Returns:
        the :class:`Observations`; entries of D are ordered by query point, then member.
    """
    probs = np.asarray(probs, dtype=np.float64)
    query_points = np.asarray(query_points, dtype=np.float64)
    if probs.ndim != 3 or probs.shape[2] != N_CLASSES or probs.shape[0] == 0:
        raise ValueError(f"probs must have shape (N_e >= 1, N, 3), got {probs.shape}")
    if query_points.shape != (probs.shape[1], 3):
        raise ValueError(f"query_points must have shape ({probs.shape[1]}, 3) to match probs, got {query_points.shape}")
    if not np.isfinite(probs).all() or (probs < 0).any():
        raise ValueError("probs must be finite and non-negative")
    mean = probs.mean(axis=0)
    occluded = mean[:, OCCLUDED] > 0.5
    votes = probs.argmax(axis=2)  # (N_e, N)
    keep = (~occluded)[None, :] & (votes != OCCLUDED)  # (N_e, N)
    query_index, member = np.nonzero(keep.T)
    labels = votes[member, query_index].astype(np.int64)
    n = probs.shape[1]
    return Observations(
        occluded=occluded,
        mean_proba=mean,
        points=query_points[query_index],
        labels=labels,
        query_index=query_index.astype(np.int64),
        member=member.astype(np.int64),
        attached_votes=np.bincount(query_index, weights=labels == ATTACHED, minlength=n).astype(np.int64),
        votes=np.bincount(query_index, minlength=n).astype(np.int64),
    )
