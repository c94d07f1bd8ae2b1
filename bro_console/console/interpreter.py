"""What an operator's command means to the loop now: one pure function from the browser's vocabulary
(:mod:`bro_console.console.operator_commands`, which names the tab, the step and the proposal on screen)
to the loop's (:data:`~bro_console.loop.shared_state.Command`; a gate decision is a
:class:`~bro_console.loop.shared_state.Decide` of a :class:`~bro_console.loop.gates.Decision`).

The emergency stop (never queued) and step-through (display only) are not loop commands; the controller
handles them itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.console import operator_commands as oc
from bro_console.core.acquisition import acquisition_spec
from bro_console.loop.gates import Decision, IncisionProposal, OnScreen
from bro_console.loop.shared_state import (Command, Decide, LoopSnapshot, Pause, ResetStop, Resume, SetAcquisition,
                                           SetMode)
from bro_console.records import DecisionKind, Gate


@dataclass(frozen=True)
class Refusal:
    """The command cannot mean anything now; ``reason`` goes back to the tab that sent it."""

    reason: str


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

    A decision about another step than the one pending is refused here; one about another proposal of
    the same step, or from a tab that did not show it live long enough (``on_screen``, what the console
    says the sending tab showed), is refused by the loop thread, which records the refusal.
    """
    if isinstance(command, oc.Pause):
        return Pause()
    if isinstance(command, oc.Resume):
        return Resume()
    if isinstance(command, oc.SetMode):
        return SetMode(command.mode)
    if isinstance(command, oc.SetAcquisition):
        try:
            acquisition_spec(command.name)
        except ValueError as error:
            return Refusal(str(error))
        return SetAcquisition(command.name)  # applied by the loop thread at its next stage boundary
    if isinstance(command, oc.ResetStop):
        return ResetStop()
    if snapshot.gate is not None and command.step != snapshot.step_index:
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
