"""The operator's control panel (the read-only panels are in ``status_panels.py``, the display controls every
browser gets in ``display_panel.py``).

The operator panel is built per client (``client.gui``) and only for a client that presented the operator
token (see ``access.py``). Its controls never act themselves: each one emits a typed
:class:`~bro_console.loop.commands.OperatorCommand` to the callback the caller gave. Nothing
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

    any state --Pause--> paused: Approve and Skip disabled (the loop refuses them too) until Resume
    any state --E-STOP--> stopped (latched): everything but Reset stop disabled; Reset stop -> paused
    supervised --Mode: autonomous--> confirmation dialog --Confirm--> autonomous (banner shown)
    live --Previous step--> stored step k (this tab): Approve, Skip, Revert, edits disabled --Back to live--> live

Every decision carries the proposal id (gate id, revision) shown in this tab: the loop refuses it when
anything else is pending. After a click, Approve and Skip stay disabled until the next proposal is shown.
An inspect click never changes anything: q* and the cut are edited only in the matching edit mode.

A tab's controls act only on what that tab shows: while it shows a stored step (step-through) Approve,
Skip, Revert and the edits are disabled there, and a new proposal (or revision) can be approved or
skipped only once this tab has shown it for ``min_dwell_s`` (Approve counts down). The console stamps every
decision with what this tab showed (:meth:`OperatorPanel.on_screen`), so the loop refuses one sent from a
stepped-back tab, for a proposal this tab did not show, or too early, and records the refusal. Approve,
Skip and Revert are made anew for each proposal (and revision) and name the one they were made for, so a
click in a browser that lags behind the server names what that browser showed. A refusal notice belongs
to the proposal on screen when it came and goes with it.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable, Mapping

import numpy as np
import viser

from bro_console.console import geometry
from bro_console.console.layers import layer_style
from bro_console.console.rules import MIN_DWELL_S
from bro_console.console.shortcuts import APPROVE, EMERGENCY_STOP, SKIP
from bro_console.console.wording import placement_note, point_words, target_placement
from bro_console.core.acquisition import ACQUISITION_FUNCTIONS, ACQUISITIONS
from bro_console.loop import commands as oc
from bro_console.loop.array_types import Floats
from bro_console.loop.gates import OnScreen
from bro_console.records import Gate
from bro_console.console.view_state import (ACQUISITION, CLASSIFIER_VOTES, POSTERIOR_MEAN, POSTERIOR_STD,
                                            ConsoleView)

INSPECT, EDIT_TARGET, EDIT_CUT = "inspects a point", "moves q* (retraction)", "adds/removes a cut point (incision)"
CLICK_MODES = (INSPECT, EDIT_TARGET, EDIT_CUT)
PLANE_COMMIT_DELAY_S = 1.5
"""Typed plane values are committed this long after the last keystroke (or at once with Apply plane)."""
INSPECTOR_COLUMNS = ((POSTERIOR_MEAN, "chance attached"), (POSTERIOR_STD, "uncertainty"),
                     (ACQUISITION, "target score"), (CLASSIFIER_VOTES, "seen attached"))
"""The inspector's history table: the layer each column shows and its heading."""
ACQUISITION_HINT = ("How the next target q* is chosen (the method's acquisition function): "
                    + "; ".join(f"{spec.name} = {spec.label}" for spec in ACQUISITIONS.values()) + ".")
INSPECTOR_STEPS = 3
"""The inspector's history table shows this many of the latest steps (it stays small in its window)."""


class OperatorPanel:
    """The control panel of one operator's browser tab.

    Args:
        client: the operator's client handle (controls are local to this tab).
        emit: receives every :class:`OperatorCommand` this tab issues.
        view: the live view when the panel is built (None: before the first step).
        history: step -> that step's layers (the inspector's history; shared, owned by the caller, which keeps
            the last :data:`INSPECTOR_STEPS` steps).
        min_dwell_s: how long this tab must have shown a proposal before it may approve or skip it.
        review: the tab of the browser's floating window (the display panel's, under its step-through) that
            gets the Inspector.
    """

    def __init__(self, client: viser.ClientHandle, *, emit: oc.CommandCallback, view: ConsoleView | None,
                 history: Mapping[int, Mapping[str, Floats]], review: viser.GuiTabHandle,
                 min_dwell_s: float = MIN_DWELL_S) -> None:
        if not (math.isfinite(min_dwell_s) and min_dwell_s >= 0.0):
            raise ValueError(f"min_dwell_s must be a finite number >= 0, got {min_dwell_s!r}")
        self._client = client
        self._emit = emit
        self._view = view
        self._history = history
        self._min_dwell_s = min_dwell_s
        self._lock = threading.RLock()  # show(), the countdown's timer and on_screen() run on different threads
        self._stored_step: int | None = None  # the stored step this tab shows (None: live)
        self._drawn: tuple[tuple[int, int], float] | None = None  # the live proposal drawn, and when (monotonic s)
        self._countdown: threading.Timer | None = None
        self._notice_for: tuple[int, int] | None = None  # the proposal on screen when the notice came
        self._inspected: int | None = None
        self._shown_id: tuple[int, int] | None = None  # the proposal whose values fill the plane fields
        self._decided: tuple[int, int] | None = None  # the proposal this tab last approved or skipped
        self._bound: tuple[int, int] | None = None  # the proposal Approve, Skip and Revert are made for
        self._orders: tuple[float | None, float | None, float | None] = (None, None, None)  # their places
        self._typing: threading.Timer | None = None  # the pending commit of typed plane values
        self._typing_lock = threading.Lock()
        gui = client.gui

        # A floating window of its own, so scrolling the control panel can never hide it.
        self.safety = gui.add_panel()
        with self.safety.add_tab("Safety", viser.Icon.ALERT_OCTAGON):
            self.emergency_stop = gui.add_button(EMERGENCY_STOP.label, color="red", icon=viser.Icon.ALERT_OCTAGON,
                                                 hint=f"Halt the robot now (latched until Reset stop). Key: {EMERGENCY_STOP.key_name}, "
                                                      "from anywhere on the page.")
            self.run_state = gui.add_markdown("")
            self.reset_stop = gui.add_button("Reset stop", icon=viser.Icon.REFRESH, visible=False,
                                             hint="Re-arm after the emergency stop: the arm lets go of the tissue "
                                                  "and backs off; then press Resume to run the step again.")
        self.safety.float(x=15, y=200)  # below viser's notices; the Step-through window is at the bottom
        self.safety.set_width(300)
        with gui.add_folder("Proposal", order=-900) as self._proposal_folder:
            self.proposal = gui.add_markdown("No proposal yet.")
            self.proposal_tag = gui.add_markdown("", visible=False)
            self.notice = gui.add_markdown("", visible=False)
            self.dismiss = gui.add_button("Dismiss", visible=False)
            self.approve, self.skip, self.revert = self._decision_buttons(None, None)
            self._orders = (self.approve.order, self.skip.order, self.revert.order)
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
            self.acquisition = gui.add_dropdown("Acquisition", ACQUISITION_FUNCTIONS, initial_value="ei",
                                                hint=ACQUISITION_HINT)
        with review:
            self.inspector = gui.add_markdown("**Inspector:** click the tissue or the surface to see the map at "
                                              "that point.")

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
            button.on_click(lambda _e, kind=kind: self._command(  # type: ignore[misc]
                lambda c, s: kind(client_id=c, step=s)))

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
                self._command(lambda c, s: oc.SetMode(client_id=c, step=s, mode=self.mode.value))

        @self.acquisition.on_update
        def _(event: viser.GuiEvent) -> None:
            if user(event):
                self._command(lambda c, s: oc.SetAcquisition(client_id=c, step=s, name=self.acquisition.value))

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

    def _decision_buttons(self, gate: Gate | None, shown: tuple[int, int] | None,
                          ) -> tuple[viser.GuiButtonHandle, viser.GuiButtonHandle, viser.GuiButtonHandle]:
        """Approve, Skip and Revert made for proposal ``shown`` at ``gate`` (None: none): a click on them
        names that proposal, whatever the server shows by the time the click arrives. The browser draws
        buttons made for a newer proposal only after that proposal's text, so a click names what it showed."""
        gui = self._client.gui
        orders = self._orders
        disabled = shown is None or shown == self._decided
        approve = gui.add_button(APPROVE.label, color="green", icon=viser.Icon.CHECK, disabled=disabled,
                                 order=orders[0], hint=f"Do what the text above says. Key: {APPROVE.key_name}.")
        skip = gui.add_button(SKIP.label, icon=viser.Icon.PLAYER_SKIP_FORWARD, disabled=disabled, order=orders[1],
                              hint=f"Go on without it (the text above says what Skip does). Key: {SKIP.key_name}.")
        revert = gui.add_button("Revert to planner", icon=viser.Icon.ARROW_BACK_UP, visible=False, order=orders[2])
        approve.on_click(lambda _e: self._decide(oc.Approve, gate, shown))
        skip.on_click(lambda _e: self._decide(oc.Skip, gate, shown))
        revert.on_click(lambda _e: self._decide(oc.Revert, gate, shown))
        return approve, skip, revert

    def _decide(self, kind: type[oc.Approve] | type[oc.Skip] | type[oc.Revert], gate: Gate | None,
                shown: tuple[int, int] | None) -> None:
        """A click on Approve, Skip or Revert made for proposal ``shown``: send it, naming that proposal."""
        if gate is None or shown is None:
            return
        with self._lock:
            current = shown == self._bound  # not a click that arrived after a newer proposal was drawn
        if kind is not oc.Revert and current:  # answered at once, before the loop has taken it: the click was heard
            with self._lock:
                self._decided = shown  # Approve and Skip stay disabled until the next proposal is shown
                self._sync_decisions()
            verb = "Approved" if kind is oc.Approve else "Skipped"
            self.proposal.content = (f"**{verb}** ({gate}): sent to the loop. The status above shows each "
                                     "stage and its elapsed time as it runs.")
        self._command(lambda c, s: kind(client_id=c, step=s, gate=gate, proposal_id=shown))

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
                self._command(lambda c, s: oc.SetMode(client_id=c, step=s, mode="autonomous"))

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
        if view is None or view.pending_gate != "retraction" or self._stored_step is not None:
            return
        angle, offset = float(self.plane_angle.value), float(self.plane_offset.value)
        if view.retraction_plane is not None and _plane_fields(view.retraction_plane) == (round(angle, 1), round(offset, 1)):
            return  # the plane on screen already is the one typed: nothing to re-plan
        self._command(lambda c, s: oc.AdjustPlane(client_id=c, step=s, angle_rad=math.radians(angle),
                                                  offset_m=offset / 1000.0, proposal_id=view.proposal_id))

    def _dismiss(self) -> None:
        self.notice.visible = self.dismiss.visible = False

    def pick(self, index: int) -> None:
        """The operator clicked query point ``index``: inspect it, and in an edit mode ask for the edit."""
        self.inspect(index)
        view = self._view
        if view is None:
            return
        mode = self.click_mode.value
        if mode != INSPECT and self._stored_step is not None:
            self.show_refusal(f"this tab shows stored step {self._stored_step}: edits act on the live proposal "
                              "only (Back to live first); this click only inspected the point")
            return
        edit = (mode == EDIT_TARGET and view.pending_gate == "retraction") or (
            mode == EDIT_CUT and view.pending_gate == "incision")
        if mode != INSPECT and not edit:
            self.show_refusal(f"'{mode}' works while a {'retraction' if mode == EDIT_TARGET else 'incision'} "
                              "is proposed; this click only inspected the point")
        if not edit:
            return  # inspecting is local to this tab: nothing is sent to the loop
        self._command(lambda c, s: oc.PickQueryPoint(client_id=c, step=s, index=index, gate=view.pending_gate,
                                                     edit=edit, proposal_id=view.proposal_id))

    def show(self, view: ConsoleView) -> None:
        """Bring the controls in line with the live ``view``; typed plane values are kept while the same
        proposal stays on screen (a redraw never eats what the operator is typing)."""
        with self._lock:
            self._view = view
            if self._stored_step is None:
                self._note_drawn(view)
            shown = view.proposal_id if view.pending_gate is not None else None
            if shown != self._bound:  # new buttons for the new proposal (in the browser, after its text)
                self._bound = shown
                self.proposal_tag.content = "" if shown is None else f"Proposal {shown[0]}, revision {shown[1]}"
                self.proposal_tag.visible = shown is not None
                for button in (self.approve, self.skip, self.revert):
                    button.remove()  # first: the page never holds two buttons named Approve
                with self._proposal_folder:
                    self.approve, self.skip, self.revert = self._decision_buttons(view.pending_gate, shown)
            self._sync_decisions()
        if self.notice.visible and view.proposal_id != self._notice_for:
            self._dismiss()  # a notice goes with the proposal it came under
        if view.mode is not None:
            self.mode.value = view.mode  # type: ignore[misc, assignment]  # viser's value setter; mypy reads it as read-only
        if view.acquisition_function in ACQUISITION_FUNCTIONS:
            self.acquisition.value = view.acquisition_function  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
        stopped = view.emergency_stopped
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
        self._show_proposal_text(keep_acknowledgement=True)
        if self._inspected is not None and self._inspected < view.n_query_points:
            self.inspect(self._inspected)

    def show_stored(self, step: int) -> None:
        """This tab shows stored step ``step``: nothing it shows is live, so it decides and edits nothing."""
        with self._lock:
            self._stored_step, self._drawn = step, None
            self._sync_decisions()
            self._show_proposal_text()

    def show_live(self) -> None:
        """This tab shows the live view again: its proposal counts as drawn now (the dwell starts again)."""
        with self._lock:
            self._stored_step = None
            if self._view is not None:
                self._note_drawn(self._view)
            self._show_proposal_text()
            self._sync_decisions()

    def _show_proposal_text(self, keep_acknowledgement: bool = False) -> None:
        """The proposal panel's text: the live proposal's, or what waits while a stored step is shown.
        ``keep_acknowledgement``: a decision sent but not yet taken keeps its "sent to the loop" line."""
        view = self._view
        if view is None:
            return
        if self._stored_step is not None:
            self.proposal.content = stored_proposal_text(self._stored_step, view)
        elif not (keep_acknowledgement and view.pending_gate is not None and view.proposal_id == self._decided):
            self.proposal.content = proposal_text(view)

    def on_screen(self) -> OnScreen:
        """What this tab shows now, as the console stamps it on a decision: the live proposal its panel drew
        (if any), since when, or the stored step it shows instead."""
        with self._lock:
            drawn, stored = self._drawn, self._stored_step
        if drawn is None:
            return OnScreen(None, stored, 0.0, self._min_dwell_s)
        return OnScreen(drawn[0], stored, time.monotonic() - drawn[1], self._min_dwell_s)

    def _note_drawn(self, view: ConsoleView) -> None:
        """Remember when this tab's panel first drew the live proposal of ``view`` (under the lock)."""
        shown = view.proposal_id if view.pending_gate is not None else None
        if shown is None:
            self._drawn = None
        elif self._drawn is None or self._drawn[0] != shown:
            self._drawn = (shown, time.monotonic())

    def _sync_decisions(self) -> None:
        """Approve, Skip, Revert and the plane fields as the state on screen allows (under the lock); while
        the dwell runs, Approve counts the seconds down and a timer enables it when it is over."""
        view = self._view
        if view is None:
            return
        live = self._stored_step is None
        pending = view.pending_gate is not None and not view.emergency_stopped and live
        can_decide = pending and view.proposal_id != self._decided and not view.paused
        left = 0.0 if self._drawn is None else self._min_dwell_s - (time.monotonic() - self._drawn[1])
        waiting = can_decide and left > 0.0
        self.approve.disabled = self.skip.disabled = not can_decide or waiting
        self.approve.label = f"{APPROVE.label} {math.ceil(left)} s" if waiting else APPROVE.label
        if not live:
            hint: str | None = f"Viewing stored step {self._stored_step}: Back to live to decide."
        elif view.paused:
            hint = "Paused: press Resume first (nothing moves while paused)."
        else:
            hint = "Enabled once the proposal has been on screen for a moment, so it can be read." if waiting else None
        self.approve.hint = self.skip.hint = hint
        self.revert.visible = view.overridden and view.pending_gate is not None
        self.revert.disabled = not pending
        editing_plane = view.pending_gate == "retraction" and not view.emergency_stopped and live
        self.plane_angle.disabled = self.plane_offset.disabled = self.apply_plane.disabled = not editing_plane
        if self._countdown is not None:
            self._countdown.cancel()
            self._countdown = None
        if waiting:  # the next tick: when the count shown drops by one (or the dwell is over)
            self._countdown = threading.Timer(left - (math.ceil(left) - 1.0), self._tick)
            self._countdown.daemon = True
            self._countdown.start()

    def close(self) -> None:
        """The tab has gone: its pending timers (the countdown, typed plane values) do nothing more."""
        with self._lock:
            if self._countdown is not None:
                self._countdown.cancel()
            self._view = None  # a timer already running finds nothing to draw
        with self._typing_lock:
            if self._typing is not None:
                self._typing.cancel()

    def _tick(self) -> None:
        with self._lock:
            self._sync_decisions()

    def show_refusal(self, reason: str) -> None:
        """Tell the operator why the loop refused this tab's last command (until dismissed, or until the
        proposal on screen now is replaced, decided or the step moves on)."""
        with self._lock:
            self._notice_for = None if self._view is None else self._view.proposal_id
            self._decided = None  # a refused decision may be made again
            self._sync_decisions()
        self.notice.content = f"**Refused:** {reason}"
        self.notice.visible = self.dismiss.visible = True

    def inspect(self, index: int) -> None:
        """Show query point ``index``'s values at this step and its history over the last
        :data:`INSPECTOR_STEPS` steps, in the surgeon's words (the point by its position in mm, not its index)."""
        if self._view is None or not 0 <= index < self._view.n_query_points:
            return
        self._inspected = index
        view = self._view
        rows = []
        history = dict(self._history)  # a snapshot: the console drops the oldest step as a new one comes
        for step in sorted(history)[-INSPECTOR_STEPS:]:
            past = history[step]
            cells = [_fmt(past.get(name), name, index) for name, _ in INSPECTOR_COLUMNS]
            rows.append(f"| {step} | {' | '.join(cells)} |")
        current = ", ".join(f"{layer_style(n).label}: {_fmt(v, n, index)}" for n, v in view.layers.items())
        header = " | ".join(title for _, title in INSPECTOR_COLUMNS)
        self.inspector.content = (
            f"**Inspector: {point_words(view.query_points[index])}**  \n{current}\n\n"
            f"| step | {header} |\n|---|---|---|---|---|\n" + "\n".join(rows))


def _plane_fields(plane: tuple[float, float, float]) -> tuple[float, float]:
    """The plane fields' values for plane (a, b, c): angle in degrees and offset in mm, 0.1 resolution."""
    a, b, c = plane
    return round(math.degrees(math.atan2(b, a)), 1), float(np.clip(round(c * 1000.0, 1), -150.0, 150.0))


def _point_mm(view: ConsoleView, index: int | None) -> str:
    if index is None:
        return "-"
    x, y = view.query_points[index, :2] * 1000.0
    return f"({x:.1f}, {y:.1f}) mm"


def _mm(point: Floats) -> str:
    return f"({point[0] * 1000:.1f}, {point[1] * 1000:.1f}) mm"


def stored_proposal_text(step: int, live: ConsoleView) -> str:
    """The proposal panel of a tab that shows stored step ``step``: not the live proposal (the 3D view
    beside it is the stored step's), only that one is waiting and how to get to it."""
    if live.pending_gate is None:
        return (f"**Viewing stored step {step}**, not the live proposal: live step {live.step} has nothing "
                "waiting for approval. **Back to live** shows the live step.")
    return (f"**Viewing stored step {step}**, not the live proposal: live step {live.step}'s {live.pending_gate} "
            "proposal is waiting. Press **Back to live** to see it and decide.")


def proposal_text(view: ConsoleView) -> str:
    """What Approve will do now, in words and millimetres (scene frame): the operator's proposal panel and a
    viewer's read-only copy of it."""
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
        spacing = geometry.grid_spacing(view.query_points)
        lifted = "" if view.lifted_mask is None else \
            f" (about {np.count_nonzero(view.lifted_mask) * spacing ** 2 * 1e4:.0f} cm\u00b2)"
        if view.acquisition_index is not None:
            xy = view.tissue_vertices[:, :2]
            placement = target_placement(view.query_points[view.acquisition_index, :2], view.retraction_plane,
                                         (xy.min(axis=0), xy.max(axis=0)), spacing / 2)
            warning = placement_note(placement)
            note += f"**{warning.replace('*', chr(92) + '*')}** " if warning else ""  # q\* inside bold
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


def _fmt(values: Floats | None, name: str, index: int) -> str:
    return "-" if values is None or index >= len(values) else layer_style(name).format(float(values[index]))
