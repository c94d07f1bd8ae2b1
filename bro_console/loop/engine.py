"""The dissection loop (paper Algorithm 1) as an explicit step machine with approval gates.

One step t:

    retraction gate (q*_t, plane_t)  ->  retract  ->  observe (RGB-D -> cloud)  ->  classify
    ->  update SBHM  ->  predict (mu_f, Sigma_f)  ->  propose incision  ->  incision gate  ->  incise
    ->  release  ->  propose q*_{t+1} (acquisition) and plane_{t+1} (planner)  ->  record

The run ends when nothing is attached (simulation), the operator stops it, or after ``max_steps``.
Step 0's q* is drawn uniformly at random (Algorithm 1, "initialize") and planned on the prior map.

State safety: every quantity a step changes (the SBHM, the pending proposal, the cut points, the step
counter) is computed on copies and committed only after the step's record is in the session store, so a
driver fault, bad observation (NaN or empty cloud) or crash mid-step leaves the loop exactly at the
last committed step: it can simply run the step again, or be resumed from the store.

Randomness: each step draws from generators seeded by (seed, step, purpose), so a resumed run makes
exactly the choices an uninterrupted one would.

Metrics (simulation only): AUPRC of mu_f against the attachment truth y_t *before* this step's incision
(the map the incision was decided on); incision accuracy of the executed cut; discs left after it.
Points already cut are not proposed again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np
from threadpoolctl import threadpool_limits

from bro_console.camera.frames import RGBDFrame, depth_to_cloud
from bro_console.camera.segmentation import segment_tissue
from bro_console.core.acquisition import ACQUISITION_FUNCTIONS, acquisition_values, select_acquisition_point
from bro_console.core.incision import candidates_with_rule
from bro_console.core.metrics import auprc
from bro_console.core.retraction import plan_retraction
from bro_console.core.sbhm import SBHM
from bro_console.loop.events import EventBus, LoopEvent
from bro_console.loop.gates import (
    Decision,
    DecisionResult,
    GateContext,
    IncisionProposal,
    RetractionProposal,
    apply_incision_override,
    apply_retraction_override,
    normalised_plane,
)
from bro_console.loop.records import (
    OperatorDecision,
    Proposal,
    SessionInfo,
    StepMetrics,
    StepRecord,
    rng_state,
)
from bro_console.loop.records import LabelCounts
from bro_console.loop.settings import LoopSettings
from bro_console.perception.observations import observations as build_observations
from bro_console.robot.dh_kinematics import DhKinematics
from bro_console.robot.driver import DriverFault
from bro_console.robot.ik import SerialKinematics
from bro_console.robot.trajectory import RetractionTrajectory, default_grasp_point, plan_retraction_trajectory

LOG = logging.getLogger(__name__)

_PURPOSE = {"init": 0, "predict": 1, "acquire": 2, "plan": 3, "classify": 4, "override": 5}

STATES = (
    "idle", "awaiting-retraction", "retracting", "observing", "classifying", "updating", "predicting",
    "awaiting-incision", "incising", "releasing", "recording", "paused", "fault", "stopped", "done",
)


class LoopError(RuntimeError):
    """A step could not be completed (bad observation, classifier failure); nothing was committed."""


class Classifier(Protocol):
    """What the loop needs of the attachment classifier (see :mod:`bro_console.perception.ensemble`)."""

    def predict_proba(self, cloud: np.ndarray, query_points: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class GroundTruth:
    """Simulation truth at one moment.

    Attributes:
        attached: (N,) int64 y_t in {0, 1}.
        discs_left: attachment discs still attached.
        visible: (N,) bool, query points the camera sees now (ray cast, the arm occluding), or None.
    """

    attached: np.ndarray
    discs_left: int
    visible: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class StepOutcome:
    """What :meth:`DissectionLoop.step` returns: the committed record, or why nothing was committed."""

    record: StepRecord | None
    reason: str = ""


def _step_rng(seed: int, step: int, purpose: str) -> np.random.Generator:
    return np.random.default_rng([seed, step, _PURPOSE[purpose]])


class DissectionLoop:
    """Algorithm 1 against any driver (simulator or dVRK), with gates, events and a session store.

    Args:
        driver: a robot driver (``observe``, ``execute_retraction``, ``release``, ``execute_incision``,
            ``stop``, ``state_json``; simulation drivers also ``ground_truth``).
        classifier: the attachment classifier (``predict_proba(cloud, query_points)`` -> (N_e, N, 3)).
        query_points: (N, 3) float64, metres, scene frame, z = 0: the grid Q (also the SBHM hinges).
        settings: the run's :class:`LoopSettings`.
        store: optional session store; with it every step is committed in one transaction.
        session_id: the session to append to (created from ``session_info`` when None).
        session_info: the session row to create (scene, backend); settings and seed are filled in.
        kinematics: the arm's kinematics for trajectory planning (default: the driver's, else the DH
            model of the PSM at the default placement).
    """

    def __init__(
        self,
        driver: Any,
        classifier: Classifier,
        query_points: np.ndarray,
        settings: LoopSettings,
        store: Any | None = None,
        session_id: int | None = None,
        session_info: SessionInfo | None = None,
        kinematics: SerialKinematics | None = None,
        tissue_centre: np.ndarray | None = None,
    ) -> None:
        q = np.asarray(query_points, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3 or q.shape[0] == 0 or not np.all(np.isfinite(q)):
            raise ValueError(f"query_points must be a finite (N, 3) array, got shape {q.shape}")
        self.driver = driver
        self.kinematics = kinematics or getattr(driver, "kinematics", None) or DhKinematics()
        self.classifier = classifier
        self.query_points = q
        self.tissue_centre = q[:, :2].mean(axis=0) if tissue_centre is None else np.asarray(tissue_centre, np.float64)[:2]
        self.settings = settings
        self.store = store
        self.events = EventBus()
        self.sbhm = SBHM(q, gamma=settings.gamma, prior_variance=settings.prior_variance)
        self.step_index = 0
        self.cut = np.zeros(q.shape[0], dtype=bool)
        self.last_record: StepRecord | None = None
        self.state = "idle"
        self.paused = False
        self._estop = threading.Event()
        self._cond = threading.Condition()
        self._pending_gate: str | None = None
        self._pending: RetractionProposal | IncisionProposal | None = None
        self._decision: Decision | None = None
        self._gate_context: GateContext | None = None
        self.mode = settings.mode
        self.acquisition = settings.acquisition
        self.finished = False
        self.session_id = session_id
        if store is not None and session_id is None:
            info = session_info or SessionInfo(scene="unknown", settings={}, seed=settings.seed, robot_backend="unknown")
            info = replace(info, settings={**info.settings, "loop": settings.to_json(),
                                           "tissue_centre": [float(v) for v in self.tissue_centre]},
                           seed=settings.seed, query_points=q)
            self.session_id = store.create_session(info)
        self.next_retraction = self._initial_proposal()

    # ------------------------------------------------------------------ resume
    @classmethod
    def from_store(cls, store: Any, session_id: int, driver: Any, classifier: Classifier) -> "DissectionLoop":
        """Continue a stored session from its last committed step with exactly the same state."""
        stored = store.session(session_id)
        settings = LoopSettings.from_json(stored.info.settings["loop"])
        if stored.info.query_points is None:
            raise ValueError(f"session {session_id} has no query points; it cannot be resumed")
        centre = stored.info.settings.get("tissue_centre")
        loop = cls(driver, classifier, stored.info.query_points, settings, store=store, session_id=session_id,
                   tissue_centre=None if centre is None else np.asarray(centre, np.float64))
        last = store.last_step(session_id)
        if last is None:
            return loop
        loop.sbhm = SBHM.from_dict(last.sbhm_state)
        loop.step_index = last.index + 1
        loop.cut = np.asarray(last.extras["cut"], dtype=bool)
        loop.last_record = last
        if hasattr(driver, "restore"):
            driver.restore(last.driver_state)
        if last.proposal.acquisition_index is None:
            loop.finished = True
            loop.next_retraction = None
        else:
            loop.next_retraction = loop._proposal_from_record(last)
        return loop

    def _proposal_from_record(self, record: StepRecord) -> RetractionProposal:
        plane = normalised_plane(tuple(record.proposal.plane))
        lifted = plane.lifted(self.query_points)
        return RetractionProposal(record.proposal.acquisition_index, plane, lifted, float(record.mu_f[lifted].sum()))

    # ------------------------------------------------------------------ proposals
    def _initial_proposal(self) -> RetractionProposal:
        rng = _step_rng(self.settings.seed, 0, "init")
        q_star = int(rng.integers(self.query_points.shape[0]))
        return self._plan(q_star, self.sbhm.predict_mean(self.query_points), 0)

    def _plan(self, q_star: int, p_attached: np.ndarray, step: int) -> RetractionProposal:
        rng = _step_rng(self.settings.seed, step, "plan")
        plan = plan_retraction(self.query_points, p_attached, q_star, self.settings.plane_samples, rng,
                               family=self.settings.plane_family, centre=self.tissue_centre)
        return RetractionProposal(q_star, plan.plane, plan.lifted_mask, plan.cost)

    # ------------------------------------------------------------------ operator interface
    def subscribe(self, callback: Callable[[LoopEvent], None]) -> Callable[[], None]:
        """Receive every later :class:`LoopEvent` on a thread of its own; returns an unsubscribe function."""
        return self.events.subscribe(callback)

    def pending(self) -> tuple[str | None, RetractionProposal | IncisionProposal | None]:
        """The gate waiting for a decision ("retraction" / "incision" / None) and its proposal."""
        with self._cond:
            return (self._pending_gate, self._pending) if self._pending_gate is not None else (None, None)

    def submit(self, decision: Decision) -> DecisionResult:
        """Offer a decision to the pending gate (thread-safe). Invalid decisions are refused with a reason."""
        with self._cond:
            if self._pending_gate is None:
                return self._refuse(decision, "no proposal is waiting for a decision")
            if decision.gate != self._pending_gate:
                return self._refuse(decision, f"the pending proposal is a {self._pending_gate}, not a {decision.gate}")
            if decision.kind not in ("approve", "override", "skip", "pause", "stop"):
                return self._refuse(decision, f"unknown decision kind {decision.kind!r}")
            if decision.kind == "override":
                try:
                    if isinstance(self._pending, RetractionProposal):
                        self._pending = apply_retraction_override(self._pending, decision, self._gate_context)
                    else:
                        self._pending = apply_incision_override(self._pending, decision)
                except (ValueError, TypeError) as error:
                    return self._refuse(decision, str(error))
                self._overrides.append(decision)
                self._publish("proposal", {"gate": self._pending_gate, "proposal": self._pending, "overridden": True})
                return DecisionResult(True)
            if decision.kind == "pause":
                self.paused = True
                self._publish("state", {"state": "paused"})
                return DecisionResult(True)
            # The gate closes now: a second click (or a script racing the loop thread) cannot decide twice.
            self._decision, self._pending_gate = decision, None
            self._cond.notify_all()
            return DecisionResult(True)

    def _refuse(self, decision: Decision, reason: str) -> DecisionResult:
        self._publish("refused", {"decision": decision, "reason": reason})
        return DecisionResult(False, reason)

    def pause(self) -> None:
        """Hold at the next gate (in any mode) until :meth:`resume`."""
        with self._cond:
            self.paused = True
        self._publish("state", {"state": "paused"})

    def resume(self) -> None:
        """Release a pause; in autonomous mode a waiting gate then approves."""
        with self._cond:
            self.paused = False
            self._cond.notify_all()
        self._publish("state", {"state": self.state})

    def set_mode(self, mode: str) -> None:
        """Switch between "autonomous" and "supervised" (takes effect at the next gate)."""
        if mode not in ("autonomous", "supervised"):
            raise ValueError(f"mode must be 'autonomous' or 'supervised', got {mode!r}")
        with self._cond:
            self.mode = mode
            self._cond.notify_all()

    def set_acquisition(self, name: str) -> None:
        """Change the acquisition function used for the next proposals."""
        if name not in ACQUISITION_FUNCTIONS:
            raise ValueError(f"acquisition must be one of {ACQUISITION_FUNCTIONS}, got {name!r}")
        self.acquisition = name

    def emergency_stop(self) -> None:
        """Halt the driver at once, from any thread and in any state; the run stops (the store is intact)."""
        self._estop.set()
        try:
            self.driver.stop()
        finally:
            with self._cond:
                self._cond.notify_all()
            self._set_state("stopped")

    @property
    def emergency_stopped(self) -> bool:
        """True after :meth:`emergency_stop`."""
        return self._estop.is_set()

    # ------------------------------------------------------------------ gates
    def _gate(self, gate: str, proposal: RetractionProposal | IncisionProposal, context: GateContext | None) -> tuple[Decision, RetractionProposal | IncisionProposal, list[Decision]]:
        with self._cond:
            self._pending_gate, self._pending, self._decision = gate, proposal, None
            self._gate_context, self._overrides = context, []
            self._set_state(f"awaiting-{gate}")
            self._publish("proposal", {"gate": gate, "proposal": proposal, "overridden": False})
            while True:
                if self._estop.is_set():
                    decision = Decision(gate, "stop", "emergency-stop")
                    break
                if self._decision is not None:
                    decision = self._decision
                    break
                if self.mode == "autonomous" and not self.paused:
                    decision = Decision(gate, "approve", "autonomous")
                    break
                self._cond.wait(timeout=0.25)
            final, overrides = self._pending, self._overrides
            self._pending_gate, self._pending, self._decision = None, None, None
        self._publish("decision", {"gate": gate, "decision": decision})
        return decision, final, overrides

    # ------------------------------------------------------------------ the step
    def run(self, max_steps: int | None = None) -> list[StepRecord]:
        """Run steps until done, stopped or ``max_steps`` more steps; returns the committed records."""
        records: list[StepRecord] = []
        limit = self.settings.max_steps if max_steps is None else min(self.settings.max_steps, self.step_index + max_steps)
        while not self.finished and self.step_index < limit and not self._estop.is_set():
            outcome = self.step()
            if outcome.record is None:
                break
            records.append(outcome.record)
        return records

    def step(self) -> StepOutcome:
        """Run one step of Algorithm 1. Returns the committed record, or a reason nothing was committed."""
        if self.finished or self.next_retraction is None:
            return StepOutcome(None, "the dissection is finished")
        if self._estop.is_set():
            return StepOutcome(None, "emergency stop")
        t, settings = self.step_index, self.settings
        timings: dict[str, float] = {}
        decisions: list[OperatorDecision] = []
        mu_prev = self.last_record.mu_f if self.last_record is not None else self.sbhm.predict_mean(self.query_points)
        context = GateContext(self.query_points, mu_prev, settings.plane_samples, [settings.seed, t, _PURPOSE["override"]],
                              settings.plane_family, self.tissue_centre)
        decision, retraction, overrides = self._gate("retraction", self.next_retraction, context)
        decisions += [self._operator_decision(d) for d in overrides]
        decisions.append(self._operator_decision(decision, retraction))
        if decision.kind == "stop":
            self.finished = decision.operator != "emergency-stop"
            self._set_state("stopped")
            return StepOutcome(None, "stopped by " + decision.operator)
        try:
            if decision.kind == "approve":
                start = time.perf_counter()
                trajectory = self._trajectory(retraction)
                timings["trajectory"] = time.perf_counter() - start
                if trajectory is not None:
                    self._set_state("retracting")
                    start = time.perf_counter()
                    self.driver.execute_retraction(trajectory)
                    timings["retract"] = time.perf_counter() - start
            return self._after_retraction(t, retraction, decisions, timings)
        except Exception as error:  # a fault, a bad observation, an e-stop: nothing is committed
            return self._abort(error)

    def _abort(self, error: Exception) -> StepOutcome:
        reason = f"{type(error).__name__}: {error}"
        LOG.warning("step %d aborted: %s", self.step_index, reason)
        if self._estop.is_set():
            self._publish("fault", {"reason": reason})
            return StepOutcome(None, reason)
        if not isinstance(error, DriverFault):
            # After a driver fault the arm is held where it is (the driver did that); commanding it
            # again would only wait for an arm that is not answering.
            try:
                self.driver.release()
            except Exception as release_error:  # the driver may be the thing that failed
                LOG.warning("release after an aborted step failed: %s", release_error)
        self._set_state("fault")
        self._publish("fault", {"reason": reason})
        return StepOutcome(None, reason)

    def _trajectory(self, retraction: RetractionProposal) -> RetractionTrajectory | None:
        """Tool waypoints for the approved retraction, planned on the tissue as the camera sees it now.

        Returns None when the lifted side holds no observed tissue (q* is already in view: nothing to
        move). Raises ValueError when the arm cannot reach a waypoint (the step is aborted, not half-done).
        """
        cloud, _, _ = self._observe()
        try:
            grasp = default_grasp_point(cloud, retraction.plane)
        except ValueError:
            LOG.info("step %d: the plane lifts no observed tissue; q* is in view without a retraction", self.step_index)
            return None
        return plan_retraction_trajectory(grasp, retraction.plane, self.kinematics)

    def _observe(self) -> tuple[np.ndarray, np.ndarray | None, RGBDFrame]:
        frame = self.driver.observe()
        if not isinstance(frame, RGBDFrame):
            raise LoopError(f"the driver returned {type(frame).__name__}, not an RGBDFrame")
        if np.isnan(frame.depth_m).all():
            raise LoopError("observation: the depth image is all NaN (camera fault)")
        cloud, colors = depth_to_cloud(frame)
        if cloud.shape[0] == 0:
            raise LoopError("observation: the point cloud is empty (no valid depth in range)")
        if self.settings.segment_tissue:
            segmented = segment_tissue(cloud, colors)
            if segmented.points.shape[0] == 0:
                raise LoopError("observation: no tissue found off the surface plane")
            cloud, colors = segmented.points, segmented.colors
        return cloud, colors, frame

    def _after_retraction(
        self, t: int, retraction: RetractionProposal, decisions: list[OperatorDecision], timings: dict[str, float]
    ) -> StepOutcome:
        settings = self.settings
        q = self.query_points
        self._set_state("observing")
        start = time.perf_counter()
        cloud, colors, _frame = self._observe()
        timings["observe"] = time.perf_counter() - start

        self._set_state("classifying")
        start = time.perf_counter()
        reseed = getattr(self.classifier, "reseed_noise", None)
        if reseed is not None:  # logit noise (the noise study) drawn per step, like every other random choice
            reseed([settings.seed, t, _PURPOSE["classify"]])
        probs = np.asarray(self.classifier.predict_proba(cloud, q), dtype=np.float64)
        if probs.ndim != 3 or probs.shape[1:] != (q.shape[0], 3) or not np.all(np.isfinite(probs)):
            raise LoopError(f"classifier returned probabilities of shape {probs.shape} (or non-finite)")
        obs = build_observations(probs, q)
        timings["classify"] = time.perf_counter() - start

        with threadpool_limits(settings.blas_threads):
            self._set_state("updating")
            start = time.perf_counter()
            sbhm = SBHM.from_dict(self.sbhm.to_dict())
            update = sbhm.update(obs.points, obs.labels, n_iter=settings.em_iterations, tol=settings.em_tol,
                                 warm_start=settings.em_warm_start)
            timings["update"] = time.perf_counter() - start

            self._set_state("predicting")
            start = time.perf_counter()
            mu, cov = sbhm.predict(q, n_samples=settings.mc_samples, rng=_step_rng(settings.seed, t, "predict"))
            timings["predict"] = time.perf_counter() - start
        self._publish("posterior", {"mu": mu, "cov_diag": np.diag(cov).copy(), "visible": obs.visible})

        truth = self.driver.ground_truth() if hasattr(self.driver, "ground_truth") else None
        candidates = candidates_with_rule(q, mu, obs.visible, settings.incision_rule) & ~self.cut
        incision = IncisionProposal(np.flatnonzero(candidates).astype(np.int64), obs.visible)
        decision, incision, overrides = self._gate("incision", incision, None)
        decisions += [self._operator_decision(d) for d in overrides]
        decisions.append(self._operator_decision(decision))
        stop_after = decision.kind == "stop"
        if self._estop.is_set():
            raise LoopError("emergency stop")
        cut_now = np.zeros(q.shape[0], dtype=bool)
        incision_accuracy = incision_accuracy_any_disc = None
        if decision.kind == "approve" and incision.indices.size:
            self._set_state("incising")
            start = time.perf_counter()
            report = self.driver.execute_incision(q[incision.indices])
            timings["incise"] = time.perf_counter() - start
            cut_now[incision.indices] = True
            accuracy = getattr(report, "accuracy", None)
            incision_accuracy = None if accuracy is None or not np.isfinite(accuracy) else float(accuracy)
            any_disc = getattr(report, "accuracy_any_disc", None)
            incision_accuracy_any_disc = None if any_disc is None or not np.isfinite(any_disc) else float(any_disc)

        self._set_state("releasing")
        start = time.perf_counter()
        self.driver.release()
        timings["release"] = time.perf_counter() - start

        after = self.driver.ground_truth() if truth is not None else None
        metrics = StepMetrics(
            auprc=None if truth is None else auprc(truth.attached, mu),
            discs_left=None if after is None else after.discs_left,
            incision_accuracy=incision_accuracy,
            incision_accuracy_any_disc=incision_accuracy_any_disc,
        )
        finished = stop_after or (after is not None and after.discs_left == 0) or t + 1 >= settings.max_steps

        start = time.perf_counter()
        if finished:
            next_retraction = None
            proposal = Proposal(None, None, incision.indices)
        else:
            acq_rng = _step_rng(settings.seed, t, "acquire")
            q_star = select_acquisition_point(self.acquisition, mu, cov, acq_rng, eps=settings.eps)
            next_retraction = self._plan(q_star, mu, t + 1)
            proposal = Proposal(q_star, np.array(next_retraction.plane.as_tuple()), incision.indices)
        timings["plan"] = time.perf_counter() - start

        record = StepRecord(
            index=t,
            cloud=cloud,
            cloud_colors=colors,
            probabilities=probs,
            observations=LabelCounts(q[obs.votes > 0], obs.attached_votes[obs.votes > 0], obs.votes[obs.votes > 0]),
            sbhm_state=sbhm.to_dict(),
            mu_f=mu,
            sigma_f=cov,
            proposal=proposal,
            rng_state=rng_state(_step_rng(settings.seed, t, "acquire")),
            decisions=tuple(decisions),
            timings_s=timings,
            driver_state=self._driver_state(),
            metrics=metrics,
            extras={
                "visible": obs.visible,
                "cut": self.cut | cut_now,
                "executed_q_star": np.array([retraction.q_star_index]),
                "executed_plane": np.array(retraction.plane.as_tuple()),
                "acquisition_values": acquisition_values(self.acquisition, mu, cov, settings.eps) if not finished else np.zeros(q.shape[0]),
                "em_iterations": np.array([update.iterations]),
                **({"truth": truth.attached} if truth is not None else {}),
                **({"truth_visible": truth.visible} if truth is not None and truth.visible is not None else {}),
            },
        )
        self._set_state("recording")
        start = time.perf_counter()
        if self.store is not None:
            self.store.append_step(self.session_id, record)
        store_seconds = time.perf_counter() - start

        # Commit: only now does the loop's state move to step t + 1.
        self.sbhm, self.cut, self.last_record = sbhm, self.cut | cut_now, record
        self.next_retraction, self.step_index, self.finished = next_retraction, t + 1, finished
        self._publish("step", {"record": record, "store_seconds": store_seconds})
        self._set_state("done" if finished else "idle")
        if finished:
            self._publish("finished", {"discs_left": metrics.discs_left})
        return StepOutcome(record)

    # ------------------------------------------------------------------ helpers
    def _driver_state(self) -> dict[str, Any]:
        """The driver's joint state (protocol) plus whatever extra state it reports (``state_json``)."""
        state: dict[str, Any] = {"driver": type(self.driver).__name__}
        try:
            joints = self.driver.joint_state()
            state.update(joints=[float(v) for v in joints.positions], jaw_rad=float(joints.jaw_rad))
        except Exception as error:  # the state is informative; a missing reading must not lose the step
            state["joint_state_error"] = str(error)
        if hasattr(self.driver, "state_json"):
            state.update(self.driver.state_json())
        return state

    def _operator_decision(self, decision: Decision, proposal: RetractionProposal | None = None) -> OperatorDecision:
        payload = decision.payload()
        if proposal is not None and decision.kind == "approve":
            payload.update(q_star_index=proposal.q_star_index, plane=list(proposal.plane.as_tuple()))
        return OperatorDecision(decision.gate, decision.kind, decision.operator, payload)

    def _set_state(self, state: str) -> None:
        assert state in STATES, state
        self.state = state
        self._publish("state", {"state": state})

    def _publish(self, kind: str, data: dict[str, Any]) -> None:
        self.events.publish(LoopEvent(kind, self.step_index, data))
