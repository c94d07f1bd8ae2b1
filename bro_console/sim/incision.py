"""Simulated incision (paper Sec. Incision, SPEC section 4).

Cutting at the incision candidates removes every remaining attachment disc that some candidate hits,
i.e. lies within the disc's radius of its centre on the surface (the paper: the discs "corresponding to
predicted incision points"; no expansion). The removed discs' nodes are unpinned by the caller.

Only for reporting is each radius expanded by 5 mm (the paper's margin): the incision accuracy of the
candidates is :func:`bro_console.core.metrics.incision_accuracy` against the discs present before the cut
(``accuracy``) and against every original disc of the scene, cut or not (``accuracy_any_disc``; SPEC
section 4: "an attachment disk" reads either way).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bro_console.core.metrics import incision_accuracy
from bro_console.sim.scene import AttachmentDisc

INCISION_MARGIN_M = 0.005


@dataclass(frozen=True)
class IncisionResult:
    """Outcome of one incision.

    Attributes:
        removed: indices (into the scene's disc list) of the discs this cut removed, ascending.
        remaining: indices of the discs still attached afterwards, ascending.
        accuracy: fraction of candidates within radius + 5 mm of a disc present before the cut; NaN
            when there were no candidates.
        n_candidates: number of candidate points.
        accuracy_any_disc: fraction of candidates within radius + 5 mm of any of the scene's discs
            (including those cut earlier); NaN when there were no candidates.
    """

    removed: tuple[int, ...]
    remaining: tuple[int, ...]
    accuracy: float
    n_candidates: int
    accuracy_any_disc: float = float("nan")


def _candidates(candidate_points: np.ndarray) -> np.ndarray:
    points = np.asarray(candidate_points, dtype=np.float64)
    if points.size == 0:
        return np.zeros((0, 2))
    if points.ndim != 2 or points.shape[1] not in (2, 3) or not np.all(np.isfinite(points)):
        raise ValueError(f"candidate_points must be finite with shape (n, 2) or (n, 3), got {points.shape}")
    return points[:, :2]


def incise(
    discs: Sequence[AttachmentDisc],
    active: Sequence[int],
    candidate_points: np.ndarray,
    margin_m: float = INCISION_MARGIN_M,
) -> IncisionResult:
    """Cut at ``candidate_points`` and report which of the ``active`` discs are removed.

    Args:
        discs: all of the scene's discs.
        active: indices of the discs still attached.
        candidate_points: (n, 2) or (n, 3) float64, metres, scene frame (z ignored); n may be 0.
        margin_m: added to each disc radius for the accuracy only (the hit test uses the plain radius).

    Returns:
        The :class:`IncisionResult`; nothing is modified.
    """
    points = _candidates(candidate_points)
    active = sorted(int(i) for i in active)
    centres = np.array([discs[i].centre for i in active]).reshape(-1, 2)
    radii = np.array([discs[i].radius_m for i in active])
    if points.shape[0] == 0 or not active:
        hit = np.zeros(len(active), dtype=bool)
    else:
        distance = np.linalg.norm(points[:, None, :] - centres[None, :, :], axis=2)
        hit = np.any(distance <= radii[None, :], axis=0)
    accuracy = incision_accuracy(points, centres, radii, margin=margin_m)
    all_centres = np.array([d.centre for d in discs]).reshape(-1, 2)
    any_disc = incision_accuracy(points, all_centres, np.array([d.radius_m for d in discs]), margin=margin_m)
    removed = tuple(i for i, h in zip(active, hit) if h)
    remaining = tuple(i for i, h in zip(active, hit) if not h)
    return IncisionResult(removed, remaining, accuracy, int(points.shape[0]), any_disc)
