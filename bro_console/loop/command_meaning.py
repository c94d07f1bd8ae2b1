"""What a command means to the loop now: one pure function, :func:`to_loop`, from the loop port's vocabulary
(:mod:`bro_console.loop.commands`, which names the tab, the step and the proposal on screen) to what the
loop thread's queue takes (:data:`~bro_console.loop.shared_state.Command`: Pause, Resume, SetMode,
SetAcquisition and ResetStop as they are; a gate decision as a :class:`~bro_console.loop.shared_state.Decide`
of a :class:`~bro_console.loop.gates.Decision`), or a :class:`Refusal`.
:meth:`~bro_console.loop.runner.LoopRunner.send` applies it and answers :data:`Outcome`.

The emergency stop (never queued) and step-through (display only) are not queued commands: ``send`` stops
at once, and a front end shows a stored step itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.core.acquisition import acquisition_spec
from bro_console.loop import commands as oc
from bro_console.loop.gates import Decision, IncisionProposal, OnScreen
from bro_console.loop.shared_state import Command, Decide, LoopSnapshot
from bro_console.records import DecisionKind, Gate


@dataclass(frozen=True)
class Accepted:
    """Nothing refused the command: the loop thread applied it (a decision, Reset stop), it is queued for the
    loop thread's next stage boundary (Pause, Resume, a setting), or it means nothing to the loop (an inspect
    click)."""


@dataclass(frozen=True)
class Refusal:
    """The command cannot mean anything now, or the loop thread refused it; ``reason`` goes back to whoever
    sent it (the console shows it to the tab)."""

    reason: str


Outcome = Accepted | Refusal
"""What became of a command sent through the port (:meth:`~bro_console.loop.port.LoopPort.send`)."""


def _decision(gate: Gate, kind: DecisionKind, command: oc.OperatorCommand, proposal_id: tuple[int, int] | None,
              on_screen: OnScreen | None, *, q_star_index: int | None = None,
              plane: tuple[float, float, float] | None = None,
              incision_indices: tuple[int, ...] | None = None) -> Decide:
    """A decision naming the proposal (gate id, revision) the operator's command was made on, and what the
    tab showed when it was sent."""
    gate_id, revision = (None, None) if proposal_id is None else (int(proposal_id[0]), int(proposal_id[1]))
    return Decide(Decision(gate, kind, command.operator, q_star_index=q_star_index, plane=plane,
                           incision_indices=incision_indices, gate_id=gate_id, revision=revision,
                           on_screen=on_screen))


def to_loop(command: oc.OperatorCommand, snapshot: LoopSnapshot,
            on_screen: OnScreen | None = None) -> Command | Refusal | None:
    """The loop command ``command`` means with the loop at ``snapshot``, a refusal, or None (nothing for the
    loop: an inspect click, an edit click with nothing pending).

    A decision about another step than the one pending is refused here (one sent from no console may name
    no step, :data:`~bro_console.loop.commands.NO_STEP`); one about another proposal of the same step, or
    from a tab that did not show it live long enough (``on_screen``, what the console says the sending tab
    showed), is refused by the loop thread, which records the refusal.
    """
    if isinstance(command, (oc.Pause, oc.Resume, oc.SetMode, oc.ResetStop)):
        return command  # the loop thread's queue takes these as they are (its audit trail names the sender)
    if isinstance(command, oc.SetAcquisition):
        try:
            acquisition_spec(command.name)
        except ValueError as error:
            return Refusal(str(error))
        return command  # applied by the loop thread at its next stage boundary
    if isinstance(command, (oc.EmergencyStop, oc.ShowStep)):
        return None  # not queued: the stop acts at once (``send``), a stored step is the front end's to show
    if snapshot.gate is not None and command.step not in (oc.NO_STEP, snapshot.step_index):
        return Refusal(f"that was step {command.step}; step {snapshot.step_index} is pending now")
    if isinstance(command, (oc.Approve, oc.Skip, oc.Revert)):
        kinds: dict[type[oc.OperatorCommand], DecisionKind] = {oc.Approve: "approve", oc.Skip: "skip",
                                                               oc.Revert: "revert"}
        kind = kinds[type(command)]
        return _decision(command.gate, kind, command, command.proposal_id, on_screen)
    if isinstance(command, oc.AdjustPlane):
        plane = (float(np.cos(command.angle_rad)), float(np.sin(command.angle_rad)), float(command.offset_m))
        return _decision("retraction", "override", command, command.proposal_id, on_screen, plane=plane)
    if isinstance(command, oc.Stop):
        if snapshot.gate is None:
            return Refusal("stop takes effect at a gate: wait for the next proposal")
        return Decide(Decision(snapshot.gate, "stop", command.operator))
    if isinstance(command, oc.PickQueryPoint):
        return _pick(command, snapshot, on_screen)
    return None


def _pick(command: oc.PickQueryPoint, snapshot: LoopSnapshot, on_screen: OnScreen | None) -> Decide | None:
    """An edit click: a new q* at the retraction gate, one point more or less to cut at the incision gate."""
    if not command.edit or command.gate is None or snapshot.gate is None:
        return None  # inspection only: a click changes nothing unless the operator chose an edit mode
    if command.gate == "retraction":
        return _decision("retraction", "override", command, command.proposal_id, on_screen,
                         q_star_index=int(command.index))
    if isinstance(snapshot.proposal, IncisionProposal):
        chosen = {int(i) for i in snapshot.proposal.indices} ^ {int(command.index)}
        return _decision("incision", "override", command, command.proposal_id, on_screen,
                         incision_indices=tuple(sorted(chosen)))
    return None
