"""The console's words: how what the loop and the store say reads to a surgeon who never read the README.

Pure functions of plain values (no viser, no loop): counts with their plural, the loop's states as a
sentence, who made a decision, a layer's value at one point, and where q* lies against the retraction that
is to expose it. The README's glossary maps these words to the method's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.loop.array_types import Floats

STATE_WORDS: dict[str, str] = {
    "idle": "ready for the next step", "awaiting-retraction": "waiting for a decision on the retraction",
    "planning-path": "planning the arm's path", "retracting": "retracting the tissue",
    "observing": "taking the camera frame", "classifying": "reading the camera frame",
    "updating": "updating the attachment map", "predicting": "updating the attachment map",
    "awaiting-incision": "waiting for a decision on the incision", "awaiting-cut": "waiting for the cut by hand",
    "incising": "cutting", "releasing": "releasing the tissue", "planning": "choosing the next target",
    "recording": "recording the step", "paused": "paused", "fault": "stopped by a fault",
    "stopped": "stopped", "done": "finished",
}
"""The loop's states (``bro_console.loop.engine.STATES``) as the status line says them."""

DECISION_WORDS: dict[str, str] = {"approve": "approved", "override": "edited", "revert": "reverted to the plan",
                                  "skip": "skipped", "pause": "paused", "stop": "stopped"}
"""A stored decision's kind as a past participle ("retraction approved by the operator")."""


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` and ``noun`` with the right number: "1 step", "3 steps", "0 discs", "1 disc"."""
    return f"{n} {noun if n == 1 else (plural or noun + 's')}"


def state_words(state: str) -> str:
    """What the loop is doing in state ``state``, in words ("retracting the tissue"); an unknown state is
    shown with its dashes as spaces."""
    return STATE_WORDS.get(state, state.replace("-", " "))


def decided_by(operator: str) -> str:
    """Who made a stored decision, as a phrase that follows the verb, without session ids: "by the operator",
    "by the robot (autonomous mode)", or "automatically (<why>)" for the loop's own decisions
    (``"auto: no incision candidates"``)."""
    if operator == "autonomous":
        return "by the robot (autonomous mode)"
    if operator.startswith("auto:"):
        return f"automatically ({operator.removeprefix('auto:').strip()})"
    return "by the operator"


def decision_sentence(gate: str, kind: str, operator: str) -> str:
    """One stored decision in words: "retraction approved by the operator"."""
    return f"{gate} {DECISION_WORDS.get(kind, kind)} {decided_by(operator)}"


def point_words(point_m: Floats) -> str:
    """A point of the surface as the inspector names it, by position ((2,) or (3,) metres, scene frame):
    "Point at (12.5, -3.0) mm"."""
    return f"Point at ({point_m[0] * 1000:.1f}, {point_m[1] * 1000:.1f}) mm"


def duration_words(seconds: float) -> str:
    """A duration as a surgeon reads it: "42 s", "3 min 05 s", "1 h 02 min"."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {(s % 3600) // 60:02d} min"


@dataclass(frozen=True)
class TargetPlacement:
    """Where q* lies against the retraction that is to expose it.

    Attributes:
        distance_m: signed distance of q* from the hinge line, metres (> 0: on the lifted side).
        on_tissue: q* lies within the tissue's footprint (the blue region is bounded by it).
        margin_m: how far inside the lifted side q* must lie to count as inside.
    """

    distance_m: float
    on_tissue: bool
    margin_m: float

    @property
    def inside(self) -> bool:
        """q* is under the tissue that lifts, at least ``margin_m`` past the hinge line."""
        return self.on_tissue and self.distance_m >= self.margin_m


def target_placement(q_star_xy: Floats, plane: tuple[float, float, float], footprint: tuple[Floats, Floats],
                     margin_m: float) -> TargetPlacement:
    """Where q* lies against the retraction about ``plane``.

    Args:
        q_star_xy: (2,) metres, scene frame.
        plane: (a, b, c), the hinge line a x + b y = c; the lifted side is a x + b y >= c.
        footprint: (lo (2,), hi (2,)) metres: the tissue's xy bounding box, which bounds the blue region.
        margin_m: how far past the hinge line q* must lie to count as inside.
    """
    a, b, c = plane
    lo, hi = (np.asarray(v, dtype=np.float64) for v in footprint)
    q = np.asarray(q_star_xy, dtype=np.float64)[:2]
    on_tissue = bool(np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9))
    return TargetPlacement(float(a * q[0] + b * q[1] - c), on_tissue, margin_m)


def placement_note(placement: TargetPlacement) -> str:
    """The proposal's warning when q* is not inside what lifts ("" when it is)."""
    if placement.inside:
        return ""
    mm = abs(placement.distance_m) * 1000.0
    if not placement.on_tissue:
        where = "beyond the edge of the tissue, outside the blue region"
    elif placement.distance_m < 0:
        where = f"{mm:.0f} mm outside the blue region, on the side that stays down"
    else:
        where = f"on the hinge line (only {mm:.0f} mm inside the blue region)"
    return (f"This plan cannot put q* inside what lifts: q* is {where}, so this retraction may not uncover "
            "it. Move q* (Clicking the tissue: moves q*), change the plane, or Skip.")
