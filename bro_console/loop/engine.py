"""The dissection loop (paper Algorithm 1) as a thin sequencer of pure stages, with approval gates.

One step t (each arrow a stage of :mod:`bro_console.loop.stages` or a driver command):

    retraction gate (q*_t, plane_t)  ->  plan trajectory  ->  retract  ->  observe  ->  classify
    ->  update SBHM  ->  predict (mu_f, Sigma_f)  ->  propose incision  ->  incision gate  ->  incise
    (an arm that cannot cut: the operator cuts by hand and answers at the cut gate)  ->  release
    ->  measure  ->  propose q*_{t+1} and plane_{t+1}  ->  record  ->  commit

This module is the sequencer and the commit; the session row and resuming are
:mod:`~bro_console.loop.session_setup`, the commands applied on the loop thread
:mod:`~bro_console.loop.command_interpreter`, the record :mod:`~bro_console.loop.step_records`, and the
thread that runs the loop behind a front end :mod:`~bro_console.loop.runner`.

The run ends when nothing is attached (simulation), the operator stops it, or after ``max_steps``.
Step 0's q* is drawn uniformly at random (Algorithm 1, "initialize") and planned on the prior map.

State safety: the loop's state (the SBHM, the cut points, the pending proposal, the step counter, the
acquisition function) is one frozen :class:`CommittedState`. Stages compute on copies; the step's record
is stored, and only then does :meth:`DissectionLoop._commit` replace the committed state, in one
assignment. A driver fault, bad observation (NaN or empty cloud), a crash or an e-stop anywhere before
that leaves the loop exactly at the last committed step: it can run the step again, or be resumed from
the store.

Threads: see :mod:`bro_console.loop.shared_state`. The thread that calls :meth:`DissectionLoop.step`
is the loop thread; operator commands reach it through one queue; other threads read snapshots.

Randomness: each step draws from generators seeded by (seed, step, purpose), so a resumed run makes
exactly the choices an uninterrupted one would.

Metrics (simulation only): AUPRC of mu_f against the attachment truth y_t *before* this step's incision
(the map the incision was decided on); incision accuracy of the executed cut; discs left after it.
Points already cut are not proposed again.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
from threadpoolctl import threadpool_limits

from bro_console.core.acquisition import acquisition_spec
from bro_console.core.exposure import ExposureMemory
from bro_console.core.sbhm import SBHM
from bro_console.loop import stages
from bro_console.loop.array_types import Floats, Mask
from bro_console.loop.command_interpreter import CommandInterpreter, OpenGate
from bro_console.loop.commands import Pause, Resume, SetAcquisition, SetMode, as_mode
from bro_console.loop.events import (
    DecisionRefused,
    EventBus,
    Faulted,
    Finished,
    GateDecided,
    LoopEvent,
    Observed,
    PosteriorReady,
    ProposalOpened,
    StateChanged,
    StepCommitted,
)
from bro_console.loop.gates import (
    CutRequest,
    Decision,
    DecisionResult,
    GateContext,
    IncisionProposal,
    NO_CANDIDATES,
    RetractionProposal,
)
from bro_console.loop.session_setup import create_session, proposal_from_record, stored_run
from bro_console.loop.settings import LoopSettings
from bro_console.loop.step_records import StepResults, build_record, driver_state, operator_decision
from bro_console.loop.shared_state import AppliedCommand, Command, CommandResult, Decide, LoopSnapshot, SharedLoopState
from bro_console.loop.stages import Classifier, LoopError
from bro_console.records import Gate, OperatorDecision, SessionInfo, StepRecord, StepStore, rng_state
from bro_console.robot.dh_kinematics import DhKinematics
from bro_console.robot.driver import DriverFault, OperatorCuts, RobotDriver, SimulatedBackend

__all__ = ["STATES", "CommittedState", "DissectionLoop", "LoopError", "StageTimer", "StepOutcome"]
from bro_console.robot.ik import SerialKinematics

LOG = logging.getLogger(__name__)

_PURPOSE = {"init": 0, "predict": 1, "acquire": 2, "plan": 3, "classify": 4, "override": 5}

STATES = (
    "idle", "awaiting-retraction", "planning-path", "retracting", "observing", "classifying", "updating",
    "predicting", "awaiting-incision", "awaiting-cut", "incising", "releasing", "planning", "recording", "paused", "fault",
    "stopped", "done",
)

DECISION_TIMEOUT_S = 10.0
"""How long :meth:`DissectionLoop.submit` waits for the loop thread to take a decision."""


@dataclass(frozen=True, eq=False)
class CommittedState:
    """Everything that moves the loop from step t to t + 1, replaced as a whole by the commit.

    Attributes:
        step_index: the next step to run.
        sbhm: the map after the last committed step.
        cut: (N,) bool, query points cut so far.
        last_record: the last committed step's record, or None.
        next_retraction: the proposal of the next step, or None when finished.
        finished: nothing attached, stopped by the operator, or the step limit reached.
        exposure: the retractions that recently failed to expose their q* (issue 21), for the next proposal.
    """

    step_index: int
    sbhm: SBHM
    cut: Mask
    last_record: StepRecord | None
    next_retraction: RetractionProposal | None
    finished: bool
    exposure: ExposureMemory = ExposureMemory()


@dataclass(frozen=True, eq=False)
class StepOutcome:
    """What :meth:`DissectionLoop.step` returns: the committed record, or why nothing was committed."""

    record: StepRecord | None
    reason: str = ""


class _StepStopped(Exception):
    """The operator stopped the run at a gate (nothing of this step is committed)."""


class StageTimer:
    """Times the stages of one step and announces each stage's state (``with timer.stage(name):``)."""

    def __init__(self, announce: Callable[[str], None]) -> None:
        self.seconds: dict[str, float] = {}
        self._announce = announce

    @contextmanager
    def stage(self, name: str, state: str | None = None) -> Iterator[None]:
        """Time the block as ``name``; announce ``state`` (a :data:`STATES` entry) first, if given."""
        if state is not None:
            self._announce(state)
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start


def _step_rng(seed: int, step: int, purpose: str) -> np.random.Generator:
    return np.random.default_rng([seed, step, _PURPOSE[purpose]])


class DissectionLoop:
    """Algorithm 1 against any driver (simulator or dVRK), with gates, events and a session store.

    Args:
        driver: the robot driver; a :class:`~bro_console.robot.driver.SimulatedBackend` also gives the
            ground truth (metrics), the tissue centre and a state to resume from.
        classifier: the attachment classifier (``predict_proba(cloud, query_points)`` -> (N_e, N, 3)).
        query_points: (N, 3) float64, metres, scene frame, z = 0: the grid Q (also the SBHM hinges).
        settings: the run's :class:`LoopSettings`.
        store: optional session store; with it every step is committed in one transaction.
        session_id: the session to append to (created from ``session_info`` when None).
        session_info: the session row to create (scene, backend); settings and seed are filled in.
        kinematics: the arm's kinematics for trajectory planning (default: the DH model of the PSM at the
            default placement).
        tissue_centre: (2,) the point the "centre" planes pass through, metres (default: the driver's
            when it is simulated, else the centroid of the query points).
    """

    def __init__(
        self,
        driver: RobotDriver,
        classifier: Classifier,
        query_points: Floats,
        settings: LoopSettings,
        store: StepStore | None = None,
        session_id: int | None = None,
        session_info: SessionInfo | None = None,
        kinematics: SerialKinematics | None = None,
        tissue_centre: Floats | None = None,
    ) -> None:
        q = np.asarray(query_points, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3 or q.shape[0] == 0 or not np.all(np.isfinite(q)):
            raise ValueError(f"query_points must be a finite (N, 3) array, got shape {q.shape}")
        if tissue_centre is None:
            tissue_centre = driver.tissue_centre() if isinstance(driver, SimulatedBackend) else q[:, :2].mean(axis=0)
        self.driver = driver
        self.kinematics: SerialKinematics = kinematics or DhKinematics()
        self.classifier = classifier
        self.query_points = q
        self.tissue_centre = np.asarray(tissue_centre, dtype=np.float64).reshape(-1)[:2]
        self.settings = settings
        self.store = store
        self.events = EventBus()
        self._shared = SharedLoopState(LoopSnapshot(mode=settings.mode, acquisition=settings.acquisition))
        self._commands = CommandInterpreter(self._shared, driver, self._publish, lambda: self.step_index)
        self._queue_services = 0
        self.session_id = session_id
        if store is not None and session_id is None:
            self.session_id = create_session(store, session_info, settings, q, self.tissue_centre)
        sbhm = SBHM(q, gamma=settings.gamma, prior_variance=settings.prior_variance)
        self._committed = CommittedState(0, sbhm, np.zeros(q.shape[0], dtype=bool), None,
                                         self._initial_proposal(sbhm), False)

    # ------------------------------------------------------------------ resume
    @classmethod
    def from_store(cls, store: StepStore, session_id: int, driver: RobotDriver,
                   classifier: Classifier) -> "DissectionLoop":
        """Continue a stored session from its last committed step with exactly the same state.

        The acquisition function is the one the last step used (an operator may have changed it mid-run).
        """
        run = stored_run(store, session_id)
        loop = cls(driver, classifier, run.query_points, run.settings, store=store, session_id=session_id,
                   tissue_centre=run.tissue_centre)
        last = run.last
        if last is None:
            return loop
        assert last.cut is not None  # stored_run checked it
        if isinstance(driver, SimulatedBackend):
            driver.restore(last.driver_state)
        finished = last.proposal.acquisition_index is None
        loop._committed = CommittedState(
            last.index + 1, SBHM.from_dict(last.sbhm_state), np.asarray(last.cut, dtype=bool), last,
            None if finished else proposal_from_record(last, loop.query_points), finished,
            ExposureMemory.from_array(last.exposure_failures))
        loop._shared.update(step_index=last.index + 1, finished=finished)
        return loop

    def _initial_proposal(self, sbhm: SBHM) -> RetractionProposal:
        rng = _step_rng(self.settings.seed, 0, "init")
        q_star = int(rng.integers(self.query_points.shape[0]))
        return stages.plan(self.query_points, sbhm.predict_mean(self.query_points), q_star, self.settings,
                           self.tissue_centre, _step_rng(self.settings.seed, 0, "plan"))

    # ------------------------------------------------------------------ committed state (read-only)
    @property
    def committed(self) -> CommittedState:
        """The state after the last committed step."""
        return self._committed

    @property
    def queue_services(self) -> int:
        """How many times the loop thread has applied its command queue so far (a loop held at a gate or
        after a stop does so a few times a second, never in a busy loop)."""
        return self._queue_services

    @property
    def step_index(self) -> int:
        """The next step to run."""
        return self._committed.step_index

    @property
    def sbhm(self) -> SBHM:
        """The map after the last committed step."""
        return self._committed.sbhm

    @property
    def cut(self) -> Mask:
        """(N,) bool, query points cut so far."""
        return self._committed.cut

    @property
    def last_record(self) -> StepRecord | None:
        """The last committed record, or None."""
        return self._committed.last_record

    @property
    def next_retraction(self) -> RetractionProposal | None:
        """The next step's retraction proposal (None when finished)."""
        return self._committed.next_retraction

    @property
    def finished(self) -> bool:
        """The dissection is over."""
        return self._committed.finished

    # ------------------------------------------------------------------ shared state (any thread)
    def snapshot(self) -> LoopSnapshot:
        """The loop as other threads may see it (immutable)."""
        return self._shared.snapshot()

    @property
    def state(self) -> str:
        """The current stage's state (one of :data:`STATES`)."""
        return self._shared.snapshot().state

    @property
    def paused(self) -> bool:
        """Whether the loop holds at gates."""
        return self._shared.snapshot().paused

    @property
    def mode(self) -> str:
        """"autonomous" or "supervised", as the loop thread last applied it."""
        return self._shared.snapshot().mode

    @property
    def acquisition(self) -> str:
        """The acquisition function for the next proposals, as the loop thread last applied it."""
        return self._shared.snapshot().acquisition

    @property
    def emergency_stopped(self) -> bool:
        """True after :meth:`emergency_stop`."""
        return self._shared.emergency_stopped

    def pending(self) -> tuple[str | None, RetractionProposal | IncisionProposal | CutRequest | None]:
        """The gate waiting for a decision ("retraction" / "incision" / "cut" / None) and its proposal."""
        snap = self._shared.snapshot()
        return (snap.gate, snap.proposal) if snap.gate is not None else (None, None)

    def command_log(self) -> tuple[AppliedCommand, ...]:
        """The audit trail of applied operator commands (:class:`~bro_console.loop.shared_state.AppliedCommand`)."""
        return self._shared.audit()

    def subscribe(self, callback: Callable[[LoopEvent], None]) -> Callable[[], None]:
        """Receive every later :class:`LoopEvent` on a thread of its own; returns an unsubscribe function."""
        return self.events.subscribe(callback)

    # ------------------------------------------------------------------ operator commands (any thread)
    def put(self, command: Command) -> Future[CommandResult]:
        """Queue an operator command for the loop thread; the future says what it did with it."""
        return self._shared.put(command)

    def submit(self, decision: Decision, timeout_s: float = DECISION_TIMEOUT_S) -> DecisionResult:
        """Offer a decision to the gate it names and wait for the loop thread's answer.

        Refused at once when no gate is open; refused (and withdrawn from the queue) when the loop thread
        does not take it within ``timeout_s``.
        """
        if self._shared.snapshot().gate is None:
            result = DecisionResult(False, "no proposal is waiting for a decision")
            self._publish(DecisionRefused(self.step_index, decision, result.reason))
            return result
        future = self._shared.put(Decide(decision))
        try:
            answer = future.result(timeout=timeout_s)
        except FutureTimeout:
            if future.cancel():
                return DecisionResult(False, f"the loop did not take the decision within {timeout_s:g} s")
            answer = future.result()
        return DecisionResult(answer.accepted, answer.reason)

    def pause(self) -> Future[CommandResult]:
        """Hold at the next gate (in any mode) until :meth:`resume` (queued for the loop thread)."""
        return self.put(Pause())

    def resume(self) -> Future[CommandResult]:
        """Release a pause; in autonomous mode a waiting gate then approves (queued)."""
        return self.put(Resume())

    def set_mode(self, mode: str) -> Future[CommandResult]:
        """Switch between "autonomous" and "supervised" (queued; ValueError at once for another mode)."""
        return self.put(SetMode(as_mode(mode)))

    def set_acquisition(self, name: str) -> Future[CommandResult]:
        """Use ``name`` for the next proposals (queued; ValueError at once for an unknown name)."""
        acquisition_spec(name)
        return self.put(SetAcquisition(name))

    def emergency_stop(self) -> None:
        """Halt the driver at once, from any thread and in any state; the run stops (the store is intact).

        Never queued: the flag is latched and the driver stopped on the calling thread.
        """
        self._shared.latch_emergency_stop()
        try:
            self.driver.stop()
        finally:
            self._publish(StateChanged(self.step_index, "stopped"))

    # ------------------------------------------------------------------ commands (the loop thread)
    def _service(self, gate: OpenGate | None = None) -> None:
        """Apply every queued command, oldest first (on the loop thread only)."""
        self._queue_services += 1
        self._commands.service(gate)

    # ------------------------------------------------------------------ gates
    def _gate(self, name: Gate, proposal: RetractionProposal | IncisionProposal | CutRequest,
              context: GateContext | None) -> OpenGate:
        """Open gate ``name`` on ``proposal`` and apply commands until it is decided. Autonomous mode approves
        the retraction and incision gates at once; the cut gate always waits for the operator."""
        gate = OpenGate(name, self._shared.snapshot().gate_id + 1, proposal, context)
        self._shared.update(gate=name, gate_id=gate.gate_id, revision=0, proposal=proposal, planned=proposal,
                            state=f"awaiting-{name}")
        self._publish(StateChanged(self.step_index, f"awaiting-{name}"))
        self._publish(ProposalOpened(self.step_index, name, gate.gate_id, 0, proposal))
        while True:
            self._service(gate)
            snap = self._shared.snapshot()
            if self._shared.emergency_stopped:
                gate.decision = Decision(name, "stop", "emergency-stop")
            elif gate.decision is None and snap.mode == "autonomous" and not snap.paused and name != "cut":
                gate.decision = Decision(name, "approve", "autonomous", gate_id=gate.gate_id,
                                         revision=gate.revision).applied()
            if gate.decision is not None:
                break
            self._shared.wait(0.25)
        self._shared.update(gate=None, proposal=None, planned=None)
        self._publish(GateDecided(self.step_index, name, gate.decision))
        return gate

    # ------------------------------------------------------------------ the step
    def run(self, max_steps: int | None = None) -> list[StepRecord]:
        """Run steps until done, stopped or ``max_steps`` more steps; returns the committed records."""
        records: list[StepRecord] = []
        limit = self.settings.max_steps if max_steps is None else min(self.settings.max_steps, self.step_index + max_steps)
        while not self.finished and self.step_index < limit and not self.emergency_stopped:
            outcome = self.step()
            if outcome.record is None:
                break
            records.append(outcome.record)
        return records

    def hold(self, timeout_s: float | None = None) -> bool:
        """On the loop thread, after a step was not completed: pause (unless e-stopped) and apply operator
        commands until the loop may run again: not paused and not e-stopped (after an e-stop that takes
        Reset stop, then Resume). True then; False when ``timeout_s`` passes first."""
        if not self.emergency_stopped and not self.paused:
            self._shared.update(paused=True)
            self._publish(StateChanged(self.step_index, "paused"))
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            self._service()
            # Judged after the service: a Resume applied in the last pass before the deadline counts (a
            # False here makes the caller hold again, and that hold would pause the loop anew).
            if not (self.paused or self.emergency_stopped):
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False
            self._shared.wait(0.25, wake_on_estop=False)

    def step(self) -> StepOutcome:
        """Run one step of Algorithm 1. Returns the committed record, or a reason nothing was committed."""
        self._service()
        committed = self._committed
        if committed.finished or committed.next_retraction is None:
            return StepOutcome(None, "the dissection is finished")
        if self.emergency_stopped:
            return StepOutcome(None, "emergency stop")
        self._shared.update(step_index=committed.step_index, fault=None)
        try:
            record, next_state = self._run_step(committed)
        except _StepStopped as stop:
            if not self.emergency_stopped:  # the operator ended the run: the only change besides a commit
                self._committed = replace(committed, finished=True)
                self._shared.update(finished=True)
            self._set_state("stopped")
            return StepOutcome(None, str(stop))
        except Exception as error:  # a fault, a bad observation, an e-stop: nothing is committed
            return self._abort(error)
        return self._commit(record, next_state)

    def _run_step(self, committed: CommittedState) -> tuple[StepRecord, CommittedState]:
        """Every stage of step t on copies; returns the record and the state to commit. Changes nothing."""
        t, settings, q = committed.step_index, self.settings, self.query_points
        assert committed.next_retraction is not None
        timer = StageTimer(self._set_state)
        decisions: list[OperatorDecision] = []
        mu_prev = committed.last_record.mu_f if committed.last_record is not None else committed.sbhm.predict_mean(q)
        context = GateContext(q, mu_prev, settings.plane_samples, [settings.seed, t, _PURPOSE["override"]],
                              settings.plane_family, self.tissue_centre)
        gate = self._gate("retraction", committed.next_retraction, context)
        retraction = gate.proposal
        assert isinstance(retraction, RetractionProposal) and gate.decision is not None
        decisions += [operator_decision(d) for d in gate.overrides]
        decisions.append(operator_decision(gate.decision, retraction))
        if gate.decision.kind == "stop":
            raise _StepStopped("stopped by " + gate.decision.operator)

        planned_retraction = gate.original
        assert isinstance(planned_retraction, RetractionProposal)
        performed = False
        if gate.decision.kind == "approve":
            self._shared.update(executing=retraction)
            with timer.stage("trajectory", "planning-path"):
                before = stages.observe(self.driver, settings.segment_tissue)
                self._publish(Observed(t, before.frame, before.cloud))
                trajectory = stages.plan_trajectory(before.cloud, retraction, self.kinematics)
            if trajectory is None:
                LOG.info("step %d: the plane lifts no observed tissue; q* is in view without a retraction", t)
            else:
                with timer.stage("retract", "retracting"):
                    self.driver.execute_retraction(trajectory)
                performed = True

        with timer.stage("observe", "observing"):
            observation = stages.observe(self.driver, settings.segment_tissue)
        self._publish(Observed(t, observation.frame, observation.cloud))
        with timer.stage("classify", "classifying"):
            classification = stages.classify(self.classifier, observation.cloud, q,
                                             [settings.seed, t, _PURPOSE["classify"]])
        data = classification.data
        exposed, exposure = None, committed.exposure.after(None, t + 1, settings.exposure.memory_steps)
        if gate.decision.kind == "approve":
            last = committed.last_record
            previous = (last.executed.q_star_index if last is not None and last.executed is not None
                        and last.executed.performed else None)
            exposed, exposure = stages.judge(classification, retraction, t, self.tissue_centre, committed.exposure,
                                             settings, q, previous)
        with threadpool_limits(settings.blas_threads):
            with timer.stage("update", "updating"):
                update = stages.update_map(committed.sbhm, data, settings)
            with timer.stage("predict", "predicting"):
                posterior = stages.predict(update.sbhm, q, settings, _step_rng(settings.seed, t, "predict"))
        self._publish(PosteriorReady(t, posterior.mu, posterior.moments.variance.copy(), data.visible))

        truth = self.driver.ground_truth() if isinstance(self.driver, SimulatedBackend) else None
        proposed_incision = stages.propose_incision(q, posterior, data.visible, committed.cut, settings.incision_rule)
        if proposed_incision.indices.size == 0 and not settings.confirm_empty_incisions:
            gate = OpenGate("incision", self._shared.snapshot().gate_id, proposed_incision, None)
            gate.decision = Decision("incision", "skip", NO_CANDIDATES).applied()
        else:
            gate = self._gate("incision", proposed_incision, None)
        incision = gate.proposal
        assert isinstance(incision, IncisionProposal) and gate.decision is not None
        decisions += [operator_decision(d) for d in gate.overrides]
        decisions.append(operator_decision(gate.decision))
        if self.emergency_stopped:
            raise LoopError("emergency stop")
        outcome = None
        if gate.decision.kind == "approve" and incision.indices.size:
            if isinstance(self.driver, OperatorCuts):
                outcome, confirmation = self._cut_by_operator(self.driver, incision)
                decisions.append(confirmation)
            else:
                with timer.stage("incise", "incising"):
                    outcome = stages.incise(self.driver, q, incision)
        cut = committed.cut | (outcome.cut_now if outcome is not None else False)
        with timer.stage("release", "releasing"):
            self.driver.release()
        self._shared.update(executing=None)

        after = self.driver.ground_truth() if isinstance(self.driver, SimulatedBackend) else None
        metrics = stages.measure(truth, after, posterior, outcome)
        finished = (gate.decision.kind == "stop" or (after is not None and after.discs_left == 0)
                    or t + 1 >= settings.max_steps)
        acquisition = self.acquisition
        with timer.stage("plan", "planning"):
            if finished:
                proposed = stages.NextProposal(None, np.zeros(q.shape[0]))
            else:
                proposed = stages.propose_next(acquisition, posterior, q, settings, self.tissue_centre,
                                               _step_rng(settings.seed, t, "acquire"),
                                               _step_rng(settings.seed, t + 1, "plan"), exposure)
        record = build_record(StepResults(
            t, observation, classification, update, posterior, proposed_incision, proposed, planned_retraction,
            retraction, performed, tuple(decisions), timer.seconds, metrics,
            None if outcome is None or not outcome.performed else incision.indices, cut, acquisition, truth,
            rng_state(_step_rng(settings.seed, t, "acquire")), driver_state(self.driver)), q)
        record = replace(record, q_star_exposed=exposed, exposure_failures=exposure.as_array())
        return record, CommittedState(t + 1, update.sbhm, cut, record, proposed.retraction, finished, exposure)

    def _cut_by_operator(self, driver: OperatorCuts,
                         incision: IncisionProposal) -> tuple[stages.IncisionOutcome, OperatorDecision]:
        """The cut gate: the operator cuts the approved incision by hand and says whether it was made; the
        answer names this gate's id and revision and is stored with who gave it and when."""
        request = CutRequest(incision.indices.copy(), self.query_points[incision.indices].copy())
        start = time.monotonic()
        gate = self._gate("cut", request, None)
        assert gate.decision is not None
        if self.emergency_stopped:
            raise LoopError("emergency stop while the operator was cutting")
        performed = gate.decision.kind == "approve"
        outcome = stages.operator_incision(driver, self.query_points, incision, performed, time.monotonic() - start)
        return outcome, operator_decision(gate.decision, cut=request)

    def _commit(self, record: StepRecord, next_state: CommittedState) -> StepOutcome:
        """Store the record, then move the loop to step t + 1: the only place the loop's state changes."""
        self._set_state("recording")
        start = time.perf_counter()
        if self.store is not None:
            assert self.session_id is not None
            try:
                self.store.append_step(self.session_id, record)
            except Exception as error:
                return self._abort(error)
        store_seconds = time.perf_counter() - start
        self._committed = next_state
        self._shared.update(step_index=next_state.step_index, finished=next_state.finished)
        self._publish(StepCommitted(record.index, record, store_seconds))
        self._set_state("done" if next_state.finished else "idle")
        if next_state.finished:
            self._publish(Finished(record.index, record.metrics.discs_left))
        return StepOutcome(record)

    def _abort(self, error: Exception) -> StepOutcome:
        reason = f"{type(error).__name__}: {error}"
        LOG.warning("step %d aborted: %s", self.step_index, reason)
        if self.emergency_stopped:
            self._publish(Faulted(self.step_index, reason))
            return StepOutcome(None, reason)
        if not isinstance(error, DriverFault):
            # After a driver fault the arm is held where it is (the driver did that); commanding it
            # again would only wait for an arm that is not answering.
            try:
                self.driver.release()
            except Exception as release_error:  # the driver may be the thing that failed
                LOG.warning("release after an aborted step failed: %s", release_error)
        self._shared.update(fault=reason, executing=None)
        self._set_state("fault")
        self._publish(Faulted(self.step_index, reason))
        return StepOutcome(None, reason)

    # ------------------------------------------------------------------ helpers
    def _set_state(self, state: str) -> None:
        assert state in STATES, state
        self._shared.update(state=state)
        self._publish(StateChanged(self.step_index, state))

    def _publish(self, event: LoopEvent) -> None:
        self.events.publish(event)
