"""Approval gates: the pending proposals an operator decides on, and how a decision is validated.

A step has two gates (issue 5): the *retraction* gate (expose q* with a plane) and the *incision* gate
(cut the candidates); on an arm that cannot cut, a third, the *cut* gate, waits for the operator to say
whether the approved incision was made by hand (:class:`CutRequest`; it never approves itself). In ``autonomous`` mode a gate approves at once; in ``supervised`` mode it waits for
an operator :class:`Decision`. Overrides are validated against the pending proposal and re-planned where
needed; an invalid decision is refused with a reason and the proposal stays pending. Nothing here talks
to a robot: the loop executes what a gate returns.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Union

import numpy as np

from bro_console.core.retraction import RetractionPlane, plan_retraction
from bro_console.loop.array_types import Floats, Indices, Mask
from bro_console.loop.json_types import JsonObject
from bro_console.records import DecisionKind, Gate


NO_CANDIDATES = "auto: no incision candidates"
"""Who skipped an incision gate that had nothing to cut (stored as the decision's operator)."""


@dataclass(frozen=True)
class OnScreen:
    """What the deciding console tab showed when the decision was sent: stamped on the server by the console
    (what that tab's panel drew, and when), never taken from the browser.

    Attributes:
        proposal_id: (gate id, revision) of the live proposal the tab's panel drew, or None (none drawn).
        stored_step: the stored step the tab showed instead of the live one (step-through), or None (live).
        on_screen_s: seconds between the tab's panel drawing ``proposal_id`` and the decision being sent.
        min_dwell_s: how long a proposal must have been on screen before it may be approved or skipped.
    """

    proposal_id: tuple[int, int] | None
    stored_step: int | None
    on_screen_s: float
    min_dwell_s: float

    def refusal(self, decision: "Decision") -> str:
        """Why ``decision`` may not act on what this tab showed, or "" when it may."""
        if self.stored_step is not None:
            return (f"this tab shows stored step {self.stored_step}, not the live proposal: press Back to live "
                    "and decide on what is pending")
        named = None if decision.gate_id is None or decision.revision is None else (decision.gate_id,
                                                                                      decision.revision)
        if self.proposal_id is None or named != self.proposal_id:
            return "this tab did not show that proposal when the decision was sent: look at the proposal again"
        if decision.kind in ("approve", "skip") and self.on_screen_s < self.min_dwell_s:
            return (f"this proposal has been on screen {self.on_screen_s:.1f} s; decisions need "
                    f"{self.min_dwell_s:.1f} s")
        return ""


@dataclass(frozen=True)
class Decision:
    """An operator's decision at a gate.

    Attributes:
        gate: "retraction", "incision" or "cut".
        kind: "approve" (execute the pending proposal; at the cut gate: the cut was made), "override"
            (change it; it stays pending until approved), "revert" (back to the planner's proposal),
            "skip" (retraction: observe without retracting; incision: cut nothing; cut: it was not
            made), "pause" or "stop" (end the run).
        operator: who decided (a console client id, a script name, "autonomous").
        q_star_index: override of the acquisition point (index into the query points).
        plane: override of the plane, (a, b, c) with the lifted side a x + b y >= c; (a, b) is normalised.
        incision_indices: override of the points to cut (indices into the query points).
        gate_id: the proposal this decision was made for (``LoopSnapshot.gate_id`` when it was shown);
            a decision for another proposal is refused. None: whichever proposal of ``gate`` is pending.
        revision: the proposal's revision shown (``LoopSnapshot.revision``: 0 as planned, +1 per accepted
            override or revert); a decision for another revision is refused. None: any.
        on_screen: what the console tab that sent it showed (:class:`OnScreen`); a decision from a tab that
            did not show this live proposal long enough is refused. None: not from a console tab.
        sent_s: when it was sent, seconds since the epoch.
        applied_s: when the loop thread applied it, seconds since the epoch (None until then).
    """

    gate: Gate
    kind: DecisionKind
    operator: str = "operator"
    q_star_index: int | None = None
    plane: tuple[float, float, float] | None = None
    incision_indices: tuple[int, ...] | None = None
    gate_id: int | None = None
    revision: int | None = None
    on_screen: OnScreen | None = None
    sent_s: float = field(default_factory=time.time)
    applied_s: float | None = None

    def applied(self) -> "Decision":
        """This decision, stamped with the time the loop thread applies it (now)."""
        return replace(self, applied_s=time.time())

    def proposal_id(self) -> dict[str, int]:
        """The proposal id the decision names (stored with it), as far as it names one."""
        return {k: int(v) for k, v in (("gate_id", self.gate_id), ("revision", self.revision)) if v is not None}

    def payload(self) -> JsonObject:
        """The override's details as JSON (stored with the step)."""
        data: JsonObject = {}
        if self.q_star_index is not None:
            data["q_star_index"] = int(self.q_star_index)
        if self.plane is not None:
            data["plane"] = [float(v) for v in self.plane]
        if self.incision_indices is not None:
            data["incision_indices"] = [int(i) for i in self.incision_indices]
        data.update(self.proposal_id())
        if self.on_screen is not None:
            data["on_screen_s"] = round(float(self.on_screen.on_screen_s), 3)
        return data


@dataclass(frozen=True, eq=False)
class RetractionProposal:
    """The retraction pending at the retraction gate.

    Attributes:
        q_star_index: index of q* in the query points.
        plane: the retraction plane (lifts q*).
        lifted_mask: (N,) bool, lifted query points.
        cost: sum of p(attached) over the lifted points (the planner's objective).
        overridden: True when an operator changed q* or the plane.
    """

    q_star_index: int
    plane: RetractionPlane
    lifted_mask: Mask
    cost: float
    overridden: bool = False


@dataclass(frozen=True, eq=False)
class IncisionProposal:
    """The incision pending at the incision gate.

    Attributes:
        indices: (k,) int64 query-point indices to cut.
        visible: (N,) bool, query points the ensemble saw at this step (only these may be cut).
        overridden: True when an operator changed the set.
    """

    indices: Indices
    visible: Mask
    overridden: bool = False


@dataclass(frozen=True, eq=False)
class CutRequest:
    """The approved incision handed to the operator to cut by hand, pending at the cut gate.

    Attributes:
        indices: (k,) int64 query-point indices of the approved incision.
        points: (k, 3) float64, metres, scene frame: where to cut.
    """

    indices: Indices
    points: Floats


GateProposal = Union[RetractionProposal, IncisionProposal, CutRequest]
"""What a gate holds while it waits for a decision."""


@dataclass(frozen=True)
class DecisionResult:
    """Whether a decision was accepted, and why not."""

    accepted: bool
    reason: str = ""


@dataclass
class GateContext:
    """What validation of a retraction override needs: the grid, the current map, the planner's rng seed
    and plane family (a re-planned q* uses the loop's own planner)."""

    query_points: Floats
    p_attached: Floats
    plane_samples: int
    planner_seed: list[int] = field(default_factory=list)
    plane_family: str = "centre"
    tissue_centre: Floats | None = None


def apply_retraction_override(
    proposal: RetractionProposal, decision: Decision, context: GateContext
) -> RetractionProposal:
    """The proposal after an override; ValueError (with the reason) if the override is invalid.

    A new q* without a plane is re-planned with the same planner as the loop; a given plane must lift
    the (new or current) q*.
    """
    n = context.query_points.shape[0]
    q_star = proposal.q_star_index if decision.q_star_index is None else decision.q_star_index
    if not isinstance(q_star, (int, np.integer)) or not 0 <= int(q_star) < n:
        raise ValueError(f"q* must be a query point index in [0, {n}), got {decision.q_star_index!r}")
    q_star = int(q_star)
    if decision.plane is None:
        if decision.q_star_index is None:
            raise ValueError("an override needs a new q* or a new plane")
        rng = np.random.default_rng(context.planner_seed + [q_star])
        plan = plan_retraction(context.query_points, context.p_attached, q_star, context.plane_samples, rng,
                               family=context.plane_family, centre=context.tissue_centre)
        return RetractionProposal(q_star, plan.plane, plan.lifted_mask, plan.cost, overridden=True)
    plane = RetractionPlane.from_coefficients(*decision.plane)
    distance = plane.signed_distance(context.query_points[q_star : q_star + 1])[0]
    if distance < 0.0:
        x, y = context.query_points[q_star, :2] * 1000.0
        raise ValueError(
            f"a plane at {np.degrees(plane.angle):.1f} deg with offset {plane.offset * 1000.0:.1f} mm does not "
            f"lift q* at ({x:.1f}, {y:.1f}) mm: it stays {-distance * 1000.0:.1f} mm on the side at rest"
        )
    lifted = plane.lifted(context.query_points)
    cost = float(context.p_attached[lifted].sum())
    return RetractionProposal(q_star, plane, lifted, cost, overridden=True)


def apply_incision_override(proposal: IncisionProposal, decision: Decision) -> IncisionProposal:
    """The incision set after an override; ValueError if a point is not a visible query point."""
    if decision.incision_indices is None:
        raise ValueError("an incision override needs incision_indices")
    indices = np.asarray(decision.incision_indices, dtype=np.int64).reshape(-1)
    n = proposal.visible.shape[0]
    bad = indices[(indices < 0) | (indices >= n)]
    if bad.size:
        raise ValueError(f"incision point {int(bad[0])} is not a query point index in [0, {n})")
    hidden = indices[~proposal.visible[indices]]
    if hidden.size:
        raise ValueError(f"incision point {int(hidden[0])} is occluded at this step: only visible points can be cut")
    return replace(proposal, indices=np.unique(indices), overridden=True)
