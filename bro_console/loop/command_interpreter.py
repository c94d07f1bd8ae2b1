"""The loop thread's command interpreter: applies the queued operator commands, oldest first, and records
each in the audit trail (:mod:`bro_console.loop.shared_state`).

A decision is checked against the gate it names (:class:`OpenGate`): its proposal id (gate id and
revision), the gate, what the console tab that sent it showed (the live proposal, drawn long enough:
:class:`~bro_console.loop.gates.OnScreen`), the kind, the pause; an override is validated and re-planned
(:mod:`bro_console.loop.gates`); at the cut gate only "cut made" (approve) or "not cut" (skip) naming the
gate's proposal id are taken. A refusal's reason goes back to whoever sent the command.
"""

from __future__ import annotations

from collections.abc import Callable

from bro_console.loop.commands import Pause, ResetStop, Resume, SetAcquisition, SetMode
from bro_console.loop.events import DecisionRefused, LoopEvent, ProposalOpened, StateChanged
from bro_console.loop.gates import (Decision, GateContext, GateProposal, IncisionProposal, RetractionProposal,
                                    apply_incision_override, apply_retraction_override)
from bro_console.loop.shared_state import Command, CommandResult, SharedLoopState
from bro_console.records import DECISION_KINDS, Gate
from bro_console.robot.driver import RobotDriver


class OpenGate:
    """A gate while it waits (owned by the loop thread): its proposal, overrides and final decision."""

    def __init__(self, name: Gate, gate_id: int, proposal: GateProposal,
                 context: GateContext | None) -> None:
        self.name = name
        self.gate_id = gate_id
        self.revision = 0
        self.original = proposal
        self.proposal = proposal
        self.context = context
        self.overrides: list[Decision] = []
        self.decision: Decision | None = None


class CommandInterpreter:
    """Applies a loop's queued commands on its loop thread.

    Args:
        shared: the loop's shared state (queue, snapshot, audit trail).
        driver: the arm (Reset stop re-arms it and lets go of the tissue).
        publish: publishes a loop event.
        step_index: the step in progress (events name it).
    """

    def __init__(self, shared: SharedLoopState, driver: RobotDriver, publish: Callable[[LoopEvent], None],
                 step_index: Callable[[], int]) -> None:
        self._shared = shared
        self._driver = driver
        self._publish = publish
        self._step_index = step_index

    def service(self, gate: OpenGate | None = None) -> None:
        """Apply every queued command, oldest first (on the loop thread only)."""
        for sequence, command, future in self._shared.take():
            result = self._apply(command, gate, sequence)
            self._shared.record(sequence, command, result)
            future.set_result(result)

    def _apply(self, command: Command, gate: OpenGate | None, sequence: int) -> CommandResult:
        if isinstance(command, Pause):
            self._shared.update(paused=True)
            self._publish(StateChanged(self._step_index(), "paused"))
        elif isinstance(command, Resume):
            self._shared.update(paused=False)
            self._publish(StateChanged(self._step_index(), self._shared.snapshot().state))
        elif isinstance(command, SetMode):
            self._shared.update(mode=command.mode)
            self._publish(StateChanged(self._step_index(), self._shared.snapshot().state))
        elif isinstance(command, SetAcquisition):
            self._shared.update(acquisition=command.name)
            self._publish(StateChanged(self._step_index(), self._shared.snapshot().state))
        elif isinstance(command, ResetStop):
            reason = self._reset_stop()
            if reason:
                return CommandResult(False, reason, sequence)
        else:
            reason = self._decide(command.decision, gate)
            if reason:
                self._publish(DecisionRefused(self._step_index(), command.decision, reason))
                return CommandResult(False, reason, sequence)
        return CommandResult(True, "", sequence)

    def _reset_stop(self) -> str:
        """Re-arm after an e-stop (:class:`ResetStop`); the refusal's reason, or "" when done."""
        if not self._shared.emergency_stopped:
            return "there is no emergency stop to reset"
        try:
            self._driver.clear_stop()
            self._driver.release()  # let go of whatever the stopped arm holds; the step re-runs from rest
        except Exception as error:
            self._driver.stop()
            return f"the arm did not let go of the tissue ({type(error).__name__}: {error}); the stop stays latched"
        self._shared.clear_emergency_stop()
        self._publish(StateChanged(self._step_index(), "paused"))
        return ""

    def _decide(self, decision: Decision, gate: OpenGate | None) -> str:
        """Apply ``decision`` to the open gate; the refusal's reason, or "" when accepted."""
        if gate is None:
            return "no proposal is waiting for a decision"
        if decision.gate_id is not None and decision.gate_id != gate.gate_id:
            return (f"that decision was for proposal {decision.gate_id}; proposal {gate.gate_id} "
                    f"({gate.name}) is pending now")
        if decision.gate != gate.name:
            return f"the pending proposal is a {gate.name}, not a {decision.gate}"
        if decision.revision is not None and decision.revision != gate.revision:
            return (f"the {gate.name} proposal changed since it was shown (revision {decision.revision} shown, "
                    f"{gate.revision} pending): look at it again")
        if decision.on_screen is not None:
            refusal = decision.on_screen.refusal(decision)
            if refusal:
                return refusal
        if decision.kind not in DECISION_KINDS:
            return f"unknown decision kind {decision.kind!r}"
        if gate.name == "cut":
            if decision.kind not in ("approve", "skip"):
                return ("the cut gate takes only 'cut made' (Approve) or 'not cut' (Skip): say whether the "
                        "incision was made first")
            if decision.gate_id is None or decision.revision is None:
                return "a cut confirmation must name the proposal (gate id and revision) it confirms"
        if decision.kind in ("approve", "skip") and self._shared.snapshot().paused:
            verb = "approving" if decision.kind == "approve" else "skipping"
            return f"the loop is paused: press Resume before {verb} (nothing moves while paused)"
        decision = decision.applied()  # stored with the time it was applied, not the gate's last decision's
        if decision.kind in ("override", "revert"):
            try:
                if decision.kind == "revert":
                    proposal = gate.original
                elif isinstance(gate.proposal, RetractionProposal):
                    assert gate.context is not None
                    proposal = apply_retraction_override(gate.proposal, decision, gate.context)
                else:
                    assert isinstance(gate.proposal, IncisionProposal)  # the cut gate took neither above
                    proposal = apply_incision_override(gate.proposal, decision)
            except (ValueError, TypeError) as error:
                return str(error)
            gate.proposal, gate.revision = proposal, gate.revision + 1
            gate.overrides.append(decision)
            self._shared.update(proposal=gate.proposal, revision=gate.revision)
            self._publish(ProposalOpened(self._step_index(), gate.name, gate.gate_id, gate.revision, gate.proposal,
                                         decision.kind == "override"))
        elif decision.kind == "pause":
            self._shared.update(paused=True)
            self._publish(StateChanged(self._step_index(), "paused"))
        else:
            gate.decision = decision
        return ""
