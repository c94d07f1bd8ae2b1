"""The operator's control panel (the read-only panels are in ``status_panels.py``, the display controls every
browser gets in ``display_panel.py``).

The operator panel is built per client (``client.gui``) and only for a client that presented the operator
token (see ``access.py``). Its controls never act themselves: each one emits a typed
:class:`~bro_console.console.operator_commands.OperatorCommand` to the callback the caller gave. Nothing
here talks to the robot.

Interaction model (what each control may do, by the state on screen)::

    no proposal ----(loop proposes)----> retraction proposed (planner's, revision 0)
        ^                                   |  Edit q* click / Apply plane -> override (revision + 1), marked
        |                                   |  "operator override"; Revert -> the planner's (revision + 1)
        |                                   |  Approve -> executing (star and plane = the executed plan)
        |                                   |  Skip     -> observe without moving
        |                                   v
        +---- released <- incise <- incision proposed (skipped by the loop when it has no candidate)
                                            |  Edit cut click -> override; Revert; Approve; Skip

    any state --Pause--> paused: Approve disabled (the loop refuses it too) until Resume
    any state --E-STOP--> stopped (latched): everything but Reset stop disabled; Reset stop -> paused
    supervised --Mode: autonomous--> confirmation dialog --Confirm--> autonomous (banner shown)

Every decision carries the proposal id (gate id, revision) shown in this tab: the loop refuses it when
anything else is pending. After a click, Approve and Skip stay disabled until the next proposal is shown.
An inspect click never changes anything: q* and the cut are edited only in the matching edit mode.
"""

from __future__ import annotations

import math
import threading
from typing import Callable, Mapping

import numpy as np
import viser

from bro_console.console import operator_commands as oc
from bro_console.console.layers import layer_style
from bro_console.core.acquisition import ACQUISITION_FUNCTIONS
from bro_console.console.view_state import (ACQUISITION, CLASSIFIER_VOTES, POSTERIOR_MEAN, POSTERIOR_STD,
                                            ConsoleView)

INSPECT, EDIT_TARGET, EDIT_CUT = "inspects a point", "moves q* (retraction)", "adds/removes a cut point (incision)"
CLICK_MODES = (INSPECT, EDIT_TARGET, EDIT_CUT)
PLANE_COMMIT_DELAY_S = 1.5
"""Typed plane values are committed this long after the last keystroke (or at once with Apply plane)."""


class OperatorPanel:
    """The control panel of one operator's browser tab.

    Args:
        client: the operator's client handle (controls are local to this tab).
        emit: receives every :class:`OperatorCommand` this tab issues.
        view: the live view when the panel is built (None: before the first step).
        history: step -> that step's layers (the inspector's history; shared, owned by the caller).
    """

    def __init__(self, client: viser.ClientHandle, *, emit: oc.CommandCallback, view: ConsoleView | None,
                 history: Mapping[int, Mapping[str, np.ndarray]]) -> None:
        self._client = client
        self._emit = emit
        self._view = view
        self._history = history
        self._inspected: int | None = None
        self._shown_id: tuple[int, int] | None = None  # the proposal whose values fill the plane fields
        self._decided: tuple[int, int] | None = None  # the proposal this tab last approved or skipped
        self._typing: threading.Timer | None = None  # the pending commit of typed plane values
        self._typing_lock = threading.Lock()
        gui = client.gui

        # A floating window of its own, so scrolling the control panel can never hide it.
        self.safety = gui.add_panel()
        with self.safety.add_tab("Safety", viser.Icon.ALERT_OCTAGON):
            self.emergency_stop = gui.add_button("EMERGENCY STOP", color="red", icon=viser.Icon.ALERT_OCTAGON,
                                                 hint="Halt the robot now (latched until Reset stop).")
            self.run_state = gui.add_markdown("")
            self.reset_stop = gui.add_button("Reset stop", icon=viser.Icon.REFRESH, visible=False,
                                             hint="Re-arm after the emergency stop: the arm lets go of the tissue "
                                                  "and backs off; then press Resume to run the step again.")
        self.safety.float(x=15, y=-70)
        self.safety.set_width(300)
        with gui.add_folder("Proposal", order=-900):
            self.proposal = gui.add_markdown("No proposal yet.")
            self.notice = gui.add_markdown("", visible=False)
            self.dismiss = gui.add_button("Dismiss", visible=False)
            self.approve = gui.add_button("Approve", color="green", icon=viser.Icon.CHECK)
            self.skip = gui.add_button("Skip", icon=viser.Icon.PLAYER_SKIP_FORWARD)
            self.revert = gui.add_button("Revert to planner", icon=viser.Icon.ARROW_BACK_UP, visible=False)
            self.click_mode = gui.add_dropdown("Clicking the tissue", CLICK_MODES, initial_value=INSPECT,
                                               hint="Inspect never changes anything; choose an edit mode to move "
                                                    "q* (retraction) or add/remove cut points (incision).")
            self.plane_angle = gui.add_number("Plane angle (deg)", 0.0, min=-180.0, max=180.0, step=0.1)
            self.plane_offset = gui.add_number("Plane offset (mm)", 0.0, min=-150.0, max=150.0, step=0.1)
            self.apply_plane = gui.add_button("Apply plane", icon=viser.Icon.CHECK,
                                              hint="Plan the retraction about the plane typed above (typed values "
                                                   f"are also applied {PLANE_COMMIT_DELAY_S:g} s after the last key).")
        with gui.add_folder("Run", order=-800):
            self.pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.resume = gui.add_button("Resume", icon=viser.Icon.PLAYER_PLAY)
            self.stop = gui.add_button("Stop session", icon=viser.Icon.PLAYER_STOP)
            self.mode = gui.add_dropdown("Mode", oc.MODES, initial_value="supervised")
            self.acquisition = gui.add_dropdown("Acquisition", ACQUISITION_FUNCTIONS, initial_value="ei")
        with gui.add_folder("Inspector", order=-450):
            self.inspector = gui.add_markdown("Click the tissue or the surface to inspect a query point.")

        self._wire()
        if view is not None:
            self.show(view)

    def _command(self, make: Callable[[int, int], oc.OperatorCommand]) -> None:
        step = self._view.step if self._view is not None else 0
        self._emit(make(self._client.client_id, step))

    def _wire(self) -> None:
        simple: list[tuple[viser.GuiButtonHandle, type[oc.OperatorCommand]]] = [
            (self.emergency_stop, oc.EmergencyStop), (self.pause, oc.Pause), (self.resume, oc.Resume),
            (self.stop, oc.Stop), (self.reset_stop, oc.ResetStop)]
        for button, kind in simple:
            button.on_click(lambda _e, kind=kind: self._command(kind))  # type: ignore[misc]

        def decide(kind: type[oc.Approve] | type[oc.Skip] | type[oc.Revert]) -> None:
            view = self._view
            if view is None or view.pending_gate is None or view.proposal_id is None:
                return
            gate, shown = view.pending_gate, view.proposal_id  # what the operator saw travels with it
            if kind is not oc.Revert:
                self._decided = shown
                self.approve.disabled = self.skip.disabled = True  # until the next proposal is shown
            if kind is not oc.Revert:  # answered at once, before the loop has taken it: the click was heard
                verb = "Approved" if kind is oc.Approve else "Skipped"
                self.proposal.content = (f"**{verb}** ({gate}): sent to the loop. The status above shows each "
                                         "stage and its elapsed time as it runs.")
            self._command(lambda c, s: kind(c, s, gate=gate, proposal_id=shown))

        self.approve.on_click(lambda _e: decide(oc.Approve))
        self.skip.on_click(lambda _e: decide(oc.Skip))
        self.revert.on_click(lambda _e: decide(oc.Revert))
        self.dismiss.on_click(lambda _e: self._dismiss())

        def user(event: viser.GuiEvent) -> bool:  # server-side assignments (show()) carry no client
            return event.client is not None

        @self.mode.on_update
        def _(event: viser.GuiEvent) -> None:
            if not user(event):
                return
            if self.mode.value == "autonomous" and (self._view is None or self._view.mode != "autonomous"):
                self._confirm_autonomous()
            else:
                self._command(lambda c, s: oc.SetMode(c, s, mode=self.mode.value))

        @self.acquisition.on_update
        def _(event: viser.GuiEvent) -> None:
            if user(event):
                self._command(lambda c, s: oc.SetAcquisition(c, s, name=self.acquisition.value))

        self.apply_plane.on_click(lambda _e: self._commit_plane())

        def typed(event: viser.GuiEvent) -> None:  # commit once typing pauses, never per keystroke
            if not user(event):
                return
            with self._typing_lock:
                if self._typing is not None:
                    self._typing.cancel()
                self._typing = threading.Timer(PLANE_COMMIT_DELAY_S, self._commit_plane)
                self._typing.daemon = True
                self._typing.start()

        self.plane_angle.on_update(typed)
        self.plane_offset.on_update(typed)

    def _confirm_autonomous(self) -> None:
        """Ask before switching to autonomous: the robot would execute every proposal without approval."""
        self.mode.value = "supervised"  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
        with self._client.gui.add_modal("Switch to autonomous?") as modal:
            self._client.gui.add_markdown(
                "In **autonomous** mode the robot executes every retraction and incision **without asking**. "
                "Pause or E-STOP stop it; switching back to supervised takes effect at the next proposal.")
            confirm = self._client.gui.add_button("Switch to autonomous", color="red")
            cancel = self._client.gui.add_button("Stay supervised")

            @confirm.on_click
            def _(_event: viser.GuiEvent) -> None:
                modal.close()
                self._command(lambda c, s: oc.SetMode(c, s, mode="autonomous"))

            @cancel.on_click
            def _(_event: viser.GuiEvent) -> None:
                modal.close()

    def _commit_plane(self) -> None:
        """Send the plane typed in the fields as an override of the proposal on screen."""
        with self._typing_lock:
            if self._typing is not None:
                self._typing.cancel()
                self._typing = None
        view = self._view
        if view is None or view.pending_gate != "retraction":
            return
        angle, offset = float(self.plane_angle.value), float(self.plane_offset.value)
        if view.retraction_plane is not None and _plane_fields(view.retraction_plane) == (round(angle, 1), round(offset, 1)):
            return  # the plane on screen already is the one typed: nothing to re-plan
        self._command(lambda c, s: oc.AdjustPlane(c, s, angle_rad=math.radians(angle), offset_m=offset / 1000.0,
                                                  proposal_id=view.proposal_id))

    def _dismiss(self) -> None:
        self.notice.visible = self.dismiss.visible = False

    def pick(self, index: int) -> None:
        """The operator clicked query point ``index``: inspect it, and in an edit mode ask for the edit."""
        self.inspect(index)
        view = self._view
        if view is None:
            return
        mode = self.click_mode.value
        edit = (mode == EDIT_TARGET and view.pending_gate == "retraction") or (
            mode == EDIT_CUT and view.pending_gate == "incision")
        if mode != INSPECT and not edit:
            self.show_refusal(f"'{mode}' works while a {'retraction' if mode == EDIT_TARGET else 'incision'} "
                              "is proposed; this click only inspected the point")
        if not edit:
            return  # inspecting is local to this tab: nothing is sent to the loop
        self._command(lambda c, s: oc.PickQueryPoint(c, s, index=index, gate=view.pending_gate, edit=edit,
                                                     proposal_id=view.proposal_id))

    def show(self, view: ConsoleView) -> None:
        """Bring the controls in line with the live ``view``; typed plane values are kept while the same
        proposal stays on screen (a redraw never eats what the operator is typing)."""
        self._view = view
        if view.mode is not None:
            self.mode.value = view.mode  # type: ignore[misc, assignment]  # viser's value setter; mypy reads it as read-only
        if view.acquisition_function in ACQUISITION_FUNCTIONS:
            self.acquisition.value = view.acquisition_function  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
        stopped = view.emergency_stopped
        can_decide = view.pending_gate is not None and not stopped and view.proposal_id != self._decided
        self.approve.disabled = not can_decide or view.paused
        self.approve.hint = "Paused: press Resume first (nothing moves while paused)." if view.paused else None
        self.skip.disabled = not can_decide
        self.revert.visible = view.overridden and view.pending_gate is not None
        editing_plane = view.pending_gate == "retraction" and not stopped
        self.plane_angle.disabled = self.plane_offset.disabled = self.apply_plane.disabled = not editing_plane
        for control in (self.pause, self.resume, self.stop, self.mode, self.acquisition):
            control.disabled = stopped or view.finished
        self.pause.disabled = self.pause.disabled or view.paused
        self.resume.disabled = self.resume.disabled or not view.paused
        self.reset_stop.visible = stopped
        self.run_state.content = _run_state_text(view)
        if view.proposal_id != self._shown_id:  # a new proposal (or revision): fill the plane fields from it
            self._shown_id = view.proposal_id
            if view.retraction_plane is not None:
                angle, offset = _plane_fields(view.retraction_plane)
                self.plane_angle.value = angle  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
                self.plane_offset.value = offset  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
        if not (view.pending_gate is not None and view.proposal_id == self._decided):
            self.proposal.content = _proposal_text(view)  # (a decision not yet taken keeps its acknowledgement)
        if self._inspected is not None and self._inspected < view.n_query_points:
            self.inspect(self._inspected)

    def show_refusal(self, reason: str) -> None:
        """Tell the operator why the loop refused this tab's last command (until dismissed or replaced)."""
        self.notice.content = f"**Refused:** {reason}"
        self.notice.visible = self.dismiss.visible = True
        self._decided = None  # a refused decision may be made again

    def inspect(self, index: int) -> None:
        """Show query point ``index``'s values at this step and its history over the steps seen so far."""
        if self._view is None or not 0 <= index < self._view.n_query_points:
            return
        self._inspected = index
        view = self._view
        q = view.query_points[index] * 1000.0
        rows = []
        for step in sorted(self._history):
            past = self._history[step]
            cells = [_fmt(past.get(name), index) for name in (POSTERIOR_MEAN, POSTERIOR_STD, ACQUISITION,
                                                              CLASSIFIER_VOTES)]
            rows.append(f"| {step} | {' | '.join(cells)} |")
        current = ", ".join(f"{layer_style(n).label}: {_fmt(v, index)}" for n, v in view.layers.items())
        self.inspector.content = (
            f"**Point at ({q[0]:.1f}, {q[1]:.1f}) mm** (query point #{index})  \n{current}\n\n"
            "| step | mean | std | acq. | votes |\n|---|---|---|---|---|\n" + "\n".join(rows))


def _plane_fields(plane: tuple[float, float, float]) -> tuple[float, float]:
    """The plane fields' values for plane (a, b, c): angle in degrees and offset in mm, 0.1 resolution."""
    a, b, c = plane
    return round(math.degrees(math.atan2(b, a)), 1), float(np.clip(round(c * 1000.0, 1), -150.0, 150.0))


def _point_mm(view: ConsoleView, index: int | None) -> str:
    if index is None:
        return "-"
    x, y = view.query_points[index, :2] * 1000.0
    return f"({x:.1f}, {y:.1f}) mm"


def _mm(point: np.ndarray) -> str:
    return f"({point[0] * 1000:.1f}, {point[1] * 1000:.1f}) mm"


def _proposal_text(view: ConsoleView) -> str:
    """What Approve will do now, in words and millimetres (scene frame)."""
    who = "**operator override**" if view.overridden else "planner's proposal"
    if view.executing and view.retraction_plane is not None:
        return (f"**Executing** the approved retraction: exposing q* at {_point_mm(view, view.acquisition_index)}. "
                "The star, the green grasp and arrow and the blue region show the plan being carried out.")
    if view.pending_gate == "cut":
        return (f"**Cut by hand** at the **{len(view.incision_candidates)} magenta points**, then Approve "
                "(the cut is made) or Skip (it was not). The answer is recorded with your session and tab.")
    if view.pending_gate == "incision":
        n = len(view.incision_candidates)
        action = f"cut at the **{n} magenta points**" if n else "cut nothing (no candidate; Skip ends the gate)"
        return (f"**Incision** ({who}): Approve will {action}; Skip cuts nothing. The map shown is this step's, "
                "updated with the observation just made.")
    if view.pending_gate == "retraction" and view.retraction_plane is not None:
        note = f"Note: {view.exposure_note[0].upper()}{view.exposure_note[1:]}. " if view.exposure_note else ""
        a, b, c = view.retraction_plane
        angle = math.degrees(math.atan2(b, a))
        lifted = "" if view.lifted_mask is None else f" ({int(np.count_nonzero(view.lifted_mask))} query points)"
        grasp = "the far edge of the blue region" if view.grasp_point is None else \
            f"the tissue at {_mm(view.grasp_point)} (green ball)"
        return (f"{note}**Retraction** ({who}): Approve will grasp {grasp}, pull it along the green arrow and fold "
                f"the blue region{lifted} up 90 deg about the hinge line at {angle:.1f} deg, offset "
                f"{c * 1000:.1f} mm, to expose q* (gold star) at {_point_mm(view, view.acquisition_index)}. "
                "Skip observes without moving.")
    return "Nothing waiting for approval."


def _run_state_text(view: ConsoleView) -> str:
    """The safety window's run state: stopped, paused, autonomous, finished."""
    if view.emergency_stopped:
        return ("**STOPPED (emergency stop latched).** The arm is halted where it is and may still hold the "
                "tissue. To continue: **Reset stop** (the arm lets go and backs off), then **Resume** (the "
                "interrupted step runs again from its start).")
    lines = []
    if view.mode == "autonomous":
        lines.append("**AUTONOMOUS:** the robot executes proposals without approval.")
    if view.paused:
        lines.append("**Paused:** nothing moves until Resume.")
    if view.finished:
        lines.append("**Finished.** " + view.status)
    return "  \n".join(lines) or "Supervised: every retraction and incision waits for Approve."


def _fmt(values: np.ndarray | None, index: int) -> str:
    return "-" if values is None or index >= len(values) else f"{float(values[index]):.3f}"
