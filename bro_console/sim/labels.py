"""Ground-truth labels of the query points (SPEC section 3, paper Sec. Classifier Training).

Classes: 0 not attached, 1 attached, 2 occluded. A query point is occluded when the camera ray to it meets
the tissue (or the arm) first. For each remaining attachment disc, if ANY of its attachment points is not
occluded, ALL its attachment points are labelled attached (1), occluded ones included (the paper's rule).
Every other visible point is 0. The plain truth y_t ignores visibility: 1 iff the point belongs to a
remaining disc.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

NOT_ATTACHED, ATTACHED, OCCLUDED = 0, 1, 2


def attachment_truth(n_query: int, disc_points: Sequence[np.ndarray]) -> np.ndarray:
    """The plain attachment map y_t.

    Args:
        n_query: number of query points N.
        disc_points: per remaining disc, the (k,) int indices of its attachment points into the query grid.

    Returns:
        (N,) int64 in {0, 1}.
    """
    truth = np.zeros(n_query, dtype=np.int64)
    for indices in disc_points:
        truth[np.asarray(indices, dtype=np.int64)] = 1
    return truth


def classifier_labels(visible: np.ndarray, disc_points: Sequence[np.ndarray]) -> np.ndarray:
    """Training / evaluation labels in {0, 1, 2}.

    Args:
        visible: (N,) bool, True where the camera sees the query point.
        disc_points: per remaining disc, the (k,) int indices of its attachment points.

    Returns:
        (N,) int64: 2 where occluded, 1 for every point of a disc with at least one visible point
        (overriding 2), 0 elsewhere.
    """
    visible = np.asarray(visible, dtype=bool)
    if visible.ndim != 1:
        raise ValueError(f"visible must have shape (N,), got {visible.shape}")
    labels = np.where(visible, NOT_ATTACHED, OCCLUDED).astype(np.int64)
    for indices in disc_points:
        indices = np.asarray(indices, dtype=np.int64)
        if visible[indices].any():
            labels[indices] = ATTACHED
    return labels


def label_counts(labels: np.ndarray) -> tuple[int, int, int]:
    """(not attached, attached, occluded) counts of a label vector."""
    counts = np.bincount(np.asarray(labels, dtype=np.int64), minlength=3)
    return int(counts[0]), int(counts[1]), int(counts[2])
