"""Exposure feedback (issue 21): did a retraction expose its acquisition point, and what to do when not.

Judgement. A retraction targets q*; after it the loop observes and classifies. q* counts as exposed when
the ensemble deems it visible on that observation,

    exposed(q*) = 1[ (1 / N_e) sum_e p_e(occluded | q*, P_t) <= 0.5 ],

the complement of the occlusion mask that builds the SBHM's data set D (SPEC section 3). A real camera
gives the same judgement. The simulator's ray cast is used only to score it.

Why retractions fail. The paper's planner (:mod:`bro_console.core.retraction`) minimises the lifted
p(attached) subject to q* being lifted with a 5 mm clearance, so the optimum puts q* about 5 mm from the
hinge, where the folded tissue still covers it (the simulated flap folds about one tissue thickness,
1-1.5 cm, behind the plane). The map then does not change at q*, and EI picks it again: a stall.

Policies (:data:`EXPOSURE_POLICIES`), each a rule for (a) which retraction kinds ("centre" half-planes
through the tissue centre, "free"-offset planes) may plan a point and with what clearance, and (b) which
points may be proposed, given the recent failures near them:

- ``"none"``: the paper's loop, no feedback (kinds: the run's plane family; clearance 5 mm).
- ``"tabu"``: a decaying tabu. The paper's planner; a point within ``radius_m`` of a q* that a retraction
  failed to expose is not proposed again for ``memory_steps`` steps.
- ``"margin"``: a plane choice that keeps q* ``margin_m`` inside the lifted side, so it is lifted clear of
  the fold. A centre half-plane can do that only when |q* - x_c| >= margin; otherwise, and when a centre
  plane already failed near q*, the free-offset family plans it (offset at most n . q* - margin). A point
  where both kinds failed within ``memory_steps`` steps is not proposed (the tabu as the last resort).

No policy proposes a point again with a kind of retraction that just failed to expose it (within the
radius and the memory).

Repeats. The judgement is optimistic: the ensemble can deem q* visible where the ray cast finds it still
under the fold (the loop's judgement agreed with the ray cast on 69 % of BOX retractions in the issue-21
study), and then nothing above reacts while the acquisition keeps ranking the same point first. So under
``"tabu"`` and ``"margin"`` a retraction whose q* lies within ``radius_m`` of the previous retraction's
q* also counts as a failure of every kind (:func:`repeat_failures`): two retractions in a row at one
point have not moved the map off it, whatever the judgement says, and a third in a row is never proposed
(the point is set aside for ``memory_steps`` steps). The paper's ``"none"`` keeps proposing it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.core.retraction import PLANE_FAMILIES, RetractionPlane

EXPOSURE_POLICIES = ("none", "tabu", "margin")
PAPER_CLEARANCE_M = 0.005
"""The planner's clearance of q* inside the lifted side in the paper's loop (5 mm)."""


@dataclass(frozen=True)
class ExposurePolicy:
    """How the loop uses exposure feedback (module docstring).

    Attributes:
        name: one of :data:`EXPOSURE_POLICIES`.
        family: the run's plane family (the kind "none" and "tabu" plan with).
        margin_m: "margin": the clearance of q* inside the lifted side (default 2 cm: the fold of about one
            tissue thickness, at most 1.5 cm, plus the paper's 5 mm).
        radius_m: a failure sets aside the points within this distance of its q* (1 cm: two grid spacings).
        memory_steps: a failure is remembered for this many steps after its own.
    """

    name: str = "margin"
    family: str = "centre"
    margin_m: float = 0.02
    radius_m: float = 0.01
    memory_steps: int = 5

    def __post_init__(self) -> None:
        if self.name not in EXPOSURE_POLICIES:
            raise ValueError(f"exposure policy must be one of {EXPOSURE_POLICIES}, got {self.name!r}")
        if self.family not in PLANE_FAMILIES:
            raise ValueError(f"plane family must be one of {PLANE_FAMILIES}, got {self.family!r}")
        if not (self.margin_m > 0 and self.radius_m >= 0 and self.memory_steps >= 1):
            raise ValueError("exposure policy: margin_m > 0, radius_m >= 0 and memory_steps >= 1 are required")

    @property
    def kinds(self) -> tuple[str, ...]:
        """The retraction kinds the policy tries, in order."""
        return ("centre", "free") if self.name == "margin" else (self.family,)

    @property
    def clearance_m(self) -> float:
        """The planner's clearance of q* inside the lifted side."""
        return self.margin_m if self.name == "margin" else PAPER_CLEARANCE_M


@dataclass(frozen=True)
class ExposureFailure:
    """A retraction of ``kind`` at step ``step`` that did not expose query point ``q_star_index``."""

    q_star_index: int
    kind: str
    step: int

    def as_row(self) -> tuple[int, int, int]:
        """(q*, kind index in :data:`PLANE_FAMILIES`, step): the stored form."""
        return (self.q_star_index, PLANE_FAMILIES.index(self.kind), self.step)

    @classmethod
    def from_row(cls, row: np.ndarray | tuple[int, int, int]) -> "ExposureFailure":
        return cls(int(row[0]), PLANE_FAMILIES[int(row[1])], int(row[2]))


@dataclass(frozen=True)
class ExposureMemory:
    """The failures the loop remembers, oldest first (a pure value: :meth:`after` returns a new one)."""

    failures: tuple[ExposureFailure, ...] = ()

    def after(self, failure: ExposureFailure | None, step: int, memory_steps: int,
              more: tuple[ExposureFailure, ...] = ()) -> "ExposureMemory":
        """The memory at step ``step``: ``failure`` and ``more`` added (a failure already remembered is
        not added twice), failures older than ``memory_steps`` forgotten."""
        added = tuple(dict.fromkeys((*(() if failure is None else (failure,)), *more)))
        kept = tuple(f for f in (*self.failures, *(f for f in added if f not in self.failures))
                     if step - f.step <= memory_steps)
        return ExposureMemory(kept)

    def as_array(self) -> np.ndarray:
        """(k, 3) int64 rows of :meth:`ExposureFailure.as_row`."""
        return np.array([f.as_row() for f in self.failures], dtype=np.int64).reshape(-1, 3)

    @classmethod
    def from_array(cls, rows: np.ndarray | None) -> "ExposureMemory":
        return cls(() if rows is None else tuple(ExposureFailure.from_row(r) for r in np.asarray(rows).reshape(-1, 3)))


def judge_exposure(p_occluded: np.ndarray, q_star_index: int) -> bool:
    """exposed(q*) of the module docstring: the ensemble-mean p(occluded) at q* is at most 0.5.

    Args:
        p_occluded: (N,) ensemble-mean p(occluded | q) on this step's observation.
        q_star_index: the retraction's q*.
    """
    p = np.asarray(p_occluded, dtype=np.float64)
    if p.ndim != 1 or not 0 <= q_star_index < p.shape[0]:
        raise ValueError(f"judge_exposure: q* {q_star_index} is not an index of a ({p.shape}) mask")
    return bool(p[q_star_index] <= 0.5)


def repeat_failures(points: np.ndarray, q_star_index: int, previous_q_star_index: int | None, step: int,
                    policy: ExposurePolicy) -> tuple[ExposureFailure, ...]:
    """The failures a repeated target adds (module docstring, "Repeats"): one per kind of the policy when
    q* at ``step`` lies within ``radius_m`` of ``previous_q_star_index`` (the q* of the previous step's
    executed retraction; None: there was none), else none; always none under ``"none"``.

        repeated = |q*_t - q*_{t-1}| <= radius_m
    """
    if policy.name == "none" or previous_q_star_index is None:
        return ()
    q = np.asarray(points, dtype=np.float64)[:, :2]
    if float(np.hypot(*(q[q_star_index] - q[previous_q_star_index]))) > policy.radius_m:
        return ()
    return tuple(ExposureFailure(q_star_index, kind, step) for kind in policy.kinds)


def plane_kind(plane: RetractionPlane, centre: np.ndarray, tolerance_m: float = 1e-6) -> str:
    """"centre" when the plane passes through the tissue centre (c = n . x_c), else "free"."""
    c = np.asarray(centre, dtype=np.float64).reshape(-1)[:2]
    return "centre" if abs(float(np.dot(plane.normal, c)) - plane.offset) <= tolerance_m else "free"


def blocked(points: np.ndarray, memory: ExposureMemory, policy: ExposurePolicy) -> dict[str, np.ndarray]:
    """Per kind, (N,) bool: the points within ``radius_m`` of a remembered failure of that kind."""
    q = np.asarray(points, dtype=np.float64)[:, :2]
    out = {kind: np.zeros(q.shape[0], dtype=bool) for kind in PLANE_FAMILIES}
    for failure in memory.failures:
        out[failure.kind] |= np.hypot(*(q - q[failure.q_star_index]).T) <= policy.radius_m
    return out


def feasible(points: np.ndarray, kind: str, policy: ExposurePolicy, centre: np.ndarray) -> np.ndarray:
    """(N,) bool: the points a retraction of ``kind`` can lift with the policy's clearance. A centre
    half-plane lifts q* by n . (q* - x_c) <= |q* - x_c|; under "margin" it must reach the margin. Other
    policies keep the paper's relaxation near the centre (every point feasible)."""
    q = np.asarray(points, dtype=np.float64)[:, :2]
    if kind == "centre" and policy.name == "margin":
        c = np.asarray(centre, dtype=np.float64).reshape(-1)[:2]
        return np.hypot(*(q - c).T) >= policy.margin_m
    return np.ones(q.shape[0], dtype=bool)


def usable_kinds(points: np.ndarray, memory: ExposureMemory, policy: ExposurePolicy,
                 centre: np.ndarray) -> dict[str, np.ndarray]:
    """Per kind of the policy, (N,) bool: feasible and not failed near the point recently. Under "none"
    the memory is ignored."""
    block = blocked(points, memory, policy) if policy.name != "none" else None
    return {kind: feasible(points, kind, policy, centre) & (True if block is None else ~block[kind])
            for kind in policy.kinds}


def allowed_points(points: np.ndarray, memory: ExposureMemory, policy: ExposurePolicy,
                   centre: np.ndarray) -> np.ndarray:
    """(N,) bool: the points some kind may still plan; all points if none (the memory then yields)."""
    usable = usable_kinds(points, memory, policy, centre)
    allowed = np.logical_or.reduce(list(usable.values()))
    return allowed if allowed.any() else np.ones(allowed.shape[0], dtype=bool)


def kind_for(points: np.ndarray, q_star_index: int, memory: ExposureMemory, policy: ExposurePolicy,
             centre: np.ndarray) -> str:
    """The first kind of the policy that may plan q* (the last kind when none may: the memory yields)."""
    usable = usable_kinds(points, memory, policy, centre)
    for kind in policy.kinds:
        if usable[kind][q_star_index]:
            return kind
    return policy.kinds[-1]
