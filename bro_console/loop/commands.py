"""The loop's command vocabulary: the typed commands a front end (the operator's panel, a script, the CLI, a
test) sends through the loop port (:meth:`~bro_console.loop.port.LoopPort.send`), and that the loop thread's
queue holds (:data:`~bro_console.loop.shared_state.Command`: Pause, Resume, SetMode, SetAcquisition and
ResetStop as they are, a gate decision as a :class:`~bro_console.loop.shared_state.Decide`).

Every command names the client that issued it (to record who decided what) and the step that was on screen
when it was issued, so the loop can refuse a command about a proposal it has already replaced. A command
that does not come from a console tab (``loop.put(Pause())``, a script, a test) names no tab
(:data:`NO_TAB`) and no step (:data:`NO_STEP`). What a command means to the loop now is
:func:`~bro_console.loop.command_meaning.to_loop`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

from bro_console.records import Gate

Mode = Literal["supervised", "autonomous"]
MODES: tuple[Mode, ...] = ("supervised", "autonomous")

ESTOP_ENDPOINT = -1
"""``client_id`` of an E-STOP through the console's E-STOP endpoint, which knows the session but not the tab."""
NO_TAB = -2
"""``client_id`` of a command that comes from no console tab (a script, the CLI, a test calling the loop)."""
NO_STEP = -1
"""``step`` of a command sent without a step on screen (a decision then is not checked against the step)."""


def as_mode(text: str) -> Mode:
    """``text`` as a :data:`Mode`; ValueError for anything but "supervised" or "autonomous"."""
    for mode in MODES:
        if text == mode:
            return mode
    raise ValueError(f"mode must be 'autonomous' or 'supervised', got {text!r}")


@dataclass(frozen=True, kw_only=True)
class OperatorCommand:
    """Base of every operator command (its fields are passed by keyword).

    Attributes:
        client_id: viser client id of the operator's browser tab (:data:`ESTOP_ENDPOINT`: an E-STOP through
            the console's E-STOP endpoint, which knows the session but not the tab; :data:`NO_TAB`: not sent
            from a console).
        step: the step shown in that tab when the command was issued (:data:`NO_STEP`: none shown).
        session: label of the operator session the tab is logged in with (the console stamps it).
    """

    client_id: int = NO_TAB
    step: int = NO_STEP
    session: str = ""

    @property
    def operator(self) -> str:
        """Who issued it, as stored with a decision: ``console:<session>/tab<client id>``
        (``console:<session>/estop-endpoint`` from the E-STOP endpoint; ``headless`` or
        ``headless:<session>`` from no console)."""
        if self.client_id == NO_TAB:
            return f"headless:{self.session}" if self.session else "headless"
        tab = "estop-endpoint" if self.client_id < 0 else f"tab{self.client_id}"  # the endpoint knows no tab
        return f"console:{self.session}/{tab}" if self.session else f"console:{tab}"


@dataclass(frozen=True)
class Approve(OperatorCommand):
    """Execute the proposal ``proposal_id`` = (gate id, revision) pending at ``gate``; the loop refuses it
    if that is no longer exactly what is pending."""

    gate: Gate
    proposal_id: tuple[int, int] | None = None


@dataclass(frozen=True)
class Skip(OperatorCommand):
    """Do not execute the proposal ``proposal_id`` pending at ``gate`` (retraction: observe without
    retracting; incision: cut nothing)."""

    gate: Gate
    proposal_id: tuple[int, int] | None = None


@dataclass(frozen=True)
class Revert(OperatorCommand):
    """Throw away the operator's overrides of proposal ``proposal_id``: back to the planner's proposal."""

    gate: Gate
    proposal_id: tuple[int, int] | None = None


@dataclass(frozen=True)
class ResetStop(OperatorCommand):
    """Re-arm after an emergency stop: the latch clears, the arm lets go of the tissue and backs off, and the
    loop stays paused until Resume (which re-runs the interrupted step from its start)."""


@dataclass(frozen=True)
class Pause(OperatorCommand):
    """Hold the loop after the current action: at the next gate (in any mode) until Resume."""


@dataclass(frozen=True)
class Resume(OperatorCommand):
    """Continue a paused loop; in autonomous mode a waiting gate then approves."""


@dataclass(frozen=True)
class Stop(OperatorCommand):
    """End the session after the current action."""


@dataclass(frozen=True)
class EmergencyStop(OperatorCommand):
    """Halt the robot now, mid-motion included."""


@dataclass(frozen=True)
class SetMode(OperatorCommand):
    """Switch between waiting for approval (supervised) and executing proposals directly (autonomous); it takes
    effect at the next gate check."""

    mode: Mode


@dataclass(frozen=True)
class SetAcquisition(OperatorCommand):
    """Choose the acquisition function (``bro_console.core.acquisition.ACQUISITIONS``) for the next proposals
    (recorded with every later step)."""

    name: str


@dataclass(frozen=True)
class AdjustPlane(OperatorCommand):
    """Override the proposed retraction plane: normal (cos angle, sin angle), offset c in metres.

    The plane is a x + b y = c with (a, b) = (cos angle_rad, sin angle_rad); the lifted side is >= c.
    """

    angle_rad: float
    offset_m: float
    proposal_id: tuple[int, int] | None = None


@dataclass(frozen=True)
class PickQueryPoint(OperatorCommand):
    """The operator clicked query point ``index`` (it is shown in the inspector).

    A click only inspects unless the operator chose an edit mode (``edit``): then, with ``gate`` the gate
    pending on screen, at "retraction" it proposes ``index`` as the new q* (the loop re-plans the plane and
    shows it, marked as an override, before approval) and at "incision" it adds ``index`` to or removes it
    from the cut.
    """

    index: int
    gate: Gate | None
    edit: bool = False
    proposal_id: tuple[int, int] | None = None


@dataclass(frozen=True)
class ShowStep(OperatorCommand):
    """Show the stored state of step ``target_step`` (step-through; re-runs nothing)."""

    target_step: int


CommandCallback = Callable[[OperatorCommand], None]
"""What a front end hands each command to (the console's panels emit through one)."""
