"""How one step's stage results become its :class:`~bro_console.records.StepRecord` (typed fields only), and
the operator decisions and driver state it stores."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from bro_console.loop import stages
from bro_console.loop.array_types import Floats, Indices, Mask
from bro_console.loop.gates import CutRequest, Decision, IncisionProposal, RetractionProposal
from bro_console.loop.json_types import JsonObject
from bro_console.records import (ExecutedRetraction, LabelCounts, OperatorDecision, Proposal, RetractionChoice,
                                 StepMetrics, StepRecord)
from bro_console.robot.driver import GroundTruth, RobotDriver, SimulatedBackend


@dataclass(frozen=True, eq=False)
class StepResults:
    """What the stages of step ``index`` produced, as the sequencer collected them.

    Attributes:
        observation, classification, update, posterior: the stages' results (:mod:`~bro_console.loop.stages`).
        incision: the incision the map proposed (before any operator override).
        next_proposal: the proposal for step t + 1 (none at the last step) and its acquisition values.
        planned: the retraction the planner proposed at this step's gate; executed: the one carried out.
        performed: whether the arm moved for it.
        decisions: the operator's decisions at this step's gates, in order.
        timings_s: seconds per stage.  metrics: the step's metrics.
        executed_incision: the query points cut (None: no cut was made).  cut: every point cut so far.
        acquisition: the acquisition function that chose ``next_proposal``.
        truth: the simulator's truth before the incision (None on a robot).
        rng_state: the step's acquisition generator state.  driver_state: the driver's JSON state.
    """

    index: int
    observation: stages.Observation
    classification: stages.Classification
    update: stages.MapUpdate
    posterior: stages.Posterior
    incision: IncisionProposal
    next_proposal: stages.NextProposal
    planned: RetractionProposal
    executed: RetractionProposal
    performed: bool
    decisions: tuple[OperatorDecision, ...]
    timings_s: dict[str, float]
    metrics: StepMetrics
    executed_incision: Indices | None
    cut: Mask
    acquisition: str
    truth: GroundTruth | None
    rng_state: JsonObject
    driver_state: JsonObject


def build_record(results: StepResults, query_points: Floats) -> StepRecord:
    """The step's record: D_t aggregated per query point seen, the map after the update, the proposals."""
    r, data = results, results.classification.data
    seen = data.votes > 0
    following = r.next_proposal.retraction
    next_plane = None if following is None else np.array(following.plane.as_tuple())
    return StepRecord(
        index=r.index,
        cloud=r.observation.cloud,
        cloud_colors=r.observation.colors,
        probabilities=r.classification.probabilities,
        observations=LabelCounts(query_points[seen], data.attached_votes[seen], data.votes[seen]),
        sbhm_state=r.update.sbhm.to_dict(),
        mu_f=r.posterior.mu,
        sigma_f=r.posterior.cov,
        proposal=Proposal(None if following is None else following.q_star_index, next_plane, r.incision.indices),
        rng_state=r.rng_state,
        decisions=r.decisions,
        timings_s=dict(r.timings_s),
        driver_state=r.driver_state,
        metrics=r.metrics,
        planned=RetractionChoice(r.planned.q_star_index, np.array(r.planned.plane.as_tuple())),
        executed=ExecutedRetraction(r.executed.q_star_index, np.array(r.executed.plane.as_tuple()), r.performed),
        executed_incision=r.executed_incision,
        visible=data.visible,
        cut=r.cut,
        acquisition=r.acquisition,
        acquisition_values=r.next_proposal.acquisition_values,
        em_iterations=r.update.iterations,
        truth=None if r.truth is None else r.truth.attached,
        truth_visible=None if r.truth is None else r.truth.visible,
    )


def driver_state(driver: RobotDriver) -> JsonObject:
    """The driver's joint state (protocol) plus a simulated backend's own state, as stored with a step."""
    state: JsonObject = {"driver": type(driver).__name__}
    try:
        joints = driver.joint_state()
        state.update(joints=[float(v) for v in joints.positions], jaw_rad=float(joints.jaw_rad))
    except Exception as error:  # the state is informative; a missing reading must not lose the step
        state["joint_state_error"] = str(error)
    if isinstance(driver, SimulatedBackend):
        state.update(driver.state_json())
    return state


def operator_decision(decision: Decision, proposal: RetractionProposal | None = None,
                      cut: CutRequest | None = None) -> OperatorDecision:
    """``decision`` as stored: the proposal id it named, an approved retraction's q* and plane, at the cut gate
    the points the operator confirmed (or denied) were cut, and its own times: when it was applied (each
    override and revert at its click, not at the gate's last decision) and when it was sent."""
    payload = decision.payload()  # includes the proposal id (gate_id, revision) the decision named
    if proposal is not None and decision.kind == "approve":
        payload.update(q_star_index=proposal.q_star_index, plane=list(proposal.plane.as_tuple()))
    if cut is not None:
        payload.update(incision_indices=[int(i) for i in cut.indices], performed=decision.kind == "approve")
    applied = decision.applied_s if decision.applied_s is not None else time.time()
    return OperatorDecision(decision.gate, decision.kind, decision.operator, payload, time_s=applied,
                            sent_s=decision.sent_s)
