"""Evaluation metrics (paper Sec. "Simulated Tissue Dissections").

- AUPRC of the SBHM's mu_f against the true attachment labels y_t, computed as average precision
  AP = sum_n (R_n - R_{n-1}) P_n over distinct score thresholds (identical to
  ``sklearn.metrics.average_precision_score``), and 1.0 when nothing is attached (paper convention).
- Incision accuracy: the fraction of incision candidates that lie inside some attachment disc expanded
  by a margin (the paper reports with disc radius + 5 mm).
"""

from __future__ import annotations

import numpy as np


def auprc(y_true: np.ndarray, scores: np.ndarray) -> float:
    """Area under the precision-recall curve as average precision.

    Args:
        y_true: (N,) labels in {0, 1}.
        scores: (N,) real scores, higher = more likely attached.

    Returns:
        AP in [0, 1]; 1.0 when ``y_true`` has no positive.
    """
    y = np.asarray(y_true)
    s = np.asarray(scores, dtype=np.float64)
    if y.ndim != 1 or s.shape != y.shape:
        raise ValueError(f"y_true and scores must be 1-D of equal length, got {y.shape} and {s.shape}")
    if not np.all((y == 0) | (y == 1)):
        raise ValueError("y_true must contain only 0 and 1")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores must be finite")
    positives = int(y.sum())
    if positives == 0:
        return 1.0
    order = np.argsort(-s, kind="mergesort")
    s_sorted, y_sorted = s[order], y[order].astype(np.float64)
    # Last index of each run of equal scores: one threshold per distinct score.
    last = np.r_[np.flatnonzero(np.diff(s_sorted)), y_sorted.size - 1]
    true_positives = np.cumsum(y_sorted)[last]
    predicted = last + 1.0
    precision = true_positives / predicted
    recall = true_positives / positives
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def incision_accuracy(
    candidate_points: np.ndarray, disc_centres: np.ndarray, disc_radii: np.ndarray, margin: float = 0.005
) -> float:
    """Fraction of candidate points within ``radius + margin`` (on the surface, xy) of some disc.

    Args:
        candidate_points: (n, 2) or (n, 3) metres, scene frame.
        disc_centres: (k, 2) or (k, 3) metres; disc_radii: (k,) metres.
        margin: metres added to every radius (paper reporting: 5 mm).

    Returns:
        Accuracy in [0, 1]; NaN when there are no candidates (undefined, not zero).
    """
    points = np.asarray(candidate_points, dtype=np.float64)
    centres = np.asarray(disc_centres, dtype=np.float64)
    radii = np.asarray(disc_radii, dtype=np.float64)
    if points.size == 0:
        return float("nan")
    if points.ndim != 2 or points.shape[1] not in (2, 3):
        raise ValueError(f"candidate_points must have shape (n, 2) or (n, 3), got {points.shape}")
    if centres.ndim != 2 or radii.shape != (centres.shape[0],):
        raise ValueError(f"disc_centres (k, 2|3) and disc_radii (k,) disagree: {centres.shape}, {radii.shape}")
    if centres.shape[0] == 0:
        return 0.0
    distances = np.linalg.norm(points[:, None, :2] - centres[None, :, :2], axis=2)
    return float(np.mean(np.any(distances <= radii[None, :] + margin, axis=1)))
