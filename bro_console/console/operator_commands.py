"""The typed commands the operator's panel sends to the loop.

Every command names the client that issued it (to record who decided what) and the step that was on screen
when it was issued, so the loop can refuse a command about a proposal it has already replaced.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Literal

from bro_console.records import Gate

Mode = Literal["supervised", "autonomous"]
MODES: tuple[Mode, ...] = ("supervised", "autonomous")


@dataclass(frozen=True)
class OperatorCommand:
    """Base of every operator command.

    Attributes:
        client_id: viser client id of the operator's browser tab (-1: an E-STOP through the console's E-STOP
            endpoint, which knows the session but not the tab).
        step: the step shown in that tab when the command was issued.
        session: label of the operator session the tab is logged in with (the console stamps it).
    """

    client_id: int
    step: int
    session: str = field(default="", kw_only=True)

    @property
    def operator(self) -> str:
        """Who issued it, as stored with a decision: ``console:<session>/tab<client id>``."""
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
    """Re-arm after an emergency stop (the arm lets go and backs off; the loop stays paused until Resume)."""


@dataclass(frozen=True)
class Pause(OperatorCommand):
    """Hold the loop after the current action."""


@dataclass(frozen=True)
class Resume(OperatorCommand):
    """Continue a paused loop."""


@dataclass(frozen=True)
class Stop(OperatorCommand):
    """End the session after the current action."""


@dataclass(frozen=True)
class EmergencyStop(OperatorCommand):
    """Halt the robot now, mid-motion included."""


@dataclass(frozen=True)
class SetMode(OperatorCommand):
    """Switch between waiting for approval (supervised) and executing proposals directly (autonomous)."""

    mode: Mode


@dataclass(frozen=True)
class SetAcquisition(OperatorCommand):
    """Choose the acquisition function (``bro_console.core.acquisition.ACQUISITION_FUNCTIONS``) for the next
    proposals."""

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
