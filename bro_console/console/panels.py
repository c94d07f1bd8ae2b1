"""The console's GUI: a read-only status panel every browser sees, and the operator's control panel.

The operator panel is built per client (``client.gui``) and only for a client that presented the operator
token (see ``access.py``). Its controls never act themselves: each one emits a typed
:class:`~bro_console.console.operator_commands.OperatorCommand` to the callback the caller gave, except the
display-only ones (layer, cloud toggle), which call the display callbacks. Nothing here talks to the robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np
import viser
from viser import uplot

from bro_console.console import operator_commands as oc
from bro_console.console.layers import colorbar_image, layer_style
from bro_console.core.acquisition import ACQUISITION_FUNCTIONS
from bro_console.console.view_state import (ACQUISITION, CLASSIFIER_VOTES, POSTERIOR_MEAN, POSTERIOR_STD,
                                            ConsoleView)


class StatusPanel:
    """Server-scoped, read-only: the status line, the colour-bar legend of the layer shown, and the metrics
    over the steps (AUPRC and discs left in simulation, map entropy always).

    Args:
        server: the viser server (every browser sees this panel).
    """

    def __init__(self, server: viser.ViserServer) -> None:
        with server.gui.add_folder("Status", order=-950):
            self.status = server.gui.add_markdown("Waiting for the first step.")
            self.legend = server.gui.add_image(np.full((72, 320, 3), 255, dtype=np.uint8), format="png")
        with server.gui.add_folder("Metrics over steps", order=20, expand_by_default=False):
            self.metrics = server.gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1)),
                (uplot.Series(label="step"), uplot.Series(label="AUPRC", stroke="#1f77b4", width=2),
                 uplot.Series(label="entropy (bits)", stroke="#d62728", width=2)),
                scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(range=(0.0, 1.0))},
                aspect=1.6)
            self.discs = server.gui.add_markdown("")
        self._legend_shown: np.ndarray | None = None

    def show(self, view: ConsoleView, layer: str, history: Mapping[int, StepMetricsRow]) -> None:
        """Show the status of ``view``, the legend of ``layer`` (a key of ``view.layers``) and ``history``."""
        line = f"**Step {view.step}** of {view.newest_step}"
        self.status.content = f"{line}  \n{view.status}" if view.status else line
        legend = colorbar_image(layer_style(layer), view.layers[layer])
        if legend is not self._legend_shown:  # cached images are shared: identity means unchanged
            self.legend.image = legend
            self._legend_shown = legend
        steps = sorted(history)
        rows = [history[s] for s in steps]
        self.metrics.data = (np.array(steps, dtype=np.float64),
                             np.array([np.nan if r.auprc is None else r.auprc for r in rows]),
                             np.array([np.nan if r.entropy_bits is None else r.entropy_bits for r in rows]))
        discs = [f"{s}: {r.discs_left}" for s, r in zip(steps, rows) if r.discs_left is not None]
        self.discs.content = ("Attached discs left, per step: " + ", ".join(discs)) if discs else ""


@dataclass(frozen=True)
class StepMetricsRow:
    """The metrics of one step the status panel plots (None where unknown)."""

    auprc: float | None
    discs_left: int | None
    entropy_bits: float | None

    @classmethod
    def of(cls, view: ConsoleView) -> "StepMetricsRow":
        return cls(view.auprc, view.discs_left, view.map_entropy_bits)


@dataclass
class DisplayCallbacks:
    """What the operator panel calls for display-only changes (they move nothing).

    Attributes:
        set_layer: show heat-map layer ``name``.
        set_cloud_visible: show or hide the observed cloud.
    """

    set_layer: Callable[[str], None]
    set_cloud_visible: Callable[[bool], None]


class OperatorPanel:
    """The control panel of one operator's browser tab.

    Args:
        client: the operator's client handle (controls are local to this tab).
        emit: receives every :class:`OperatorCommand` this tab issues.
        display: display-only callbacks.
        view: the view on screen when the panel is built (None: before the first step).
        layer: the heat-map layer shown.
        history: step -> that step's layers (the inspector's history; shared, owned by the caller).
    """

    def __init__(self, client: viser.ClientHandle, *, emit: oc.CommandCallback, display: DisplayCallbacks,
                 view: ConsoleView | None, layer: str | None,
                 history: Mapping[int, Mapping[str, np.ndarray]]) -> None:
        self._client = client
        self._emit = emit
        self._display = display
        self._view = view
        self._history = history
        self._inspected: int | None = None
        self._layer_by_label: dict[str, str] = {}
        gui = client.gui

        # A floating window of its own, so scrolling the control panel can never hide it.
        self.safety = gui.add_panel()
        with self.safety.add_tab("Safety", viser.Icon.ALERT_OCTAGON):
            self.emergency_stop = gui.add_button("EMERGENCY STOP", color="red", icon=viser.Icon.ALERT_OCTAGON,
                                                 hint="Halt the robot now.")
        self.safety.float(x=15, y=-70)
        self.safety.set_width(240)
        with gui.add_folder("Proposal", order=-900):
            self.proposal = gui.add_markdown("No proposal yet.")
            self.notice = gui.add_markdown("", visible=False)
            self.approve = gui.add_button("Approve", color="green", icon=viser.Icon.CHECK)
            self.skip = gui.add_button("Skip", icon=viser.Icon.PLAYER_SKIP_FORWARD)
            self.plane_angle = gui.add_slider("Plane angle (deg)", -180.0, 180.0, 1.0, 0.0)
            self.plane_offset = gui.add_slider("Plane offset (mm)", -150.0, 150.0, 0.5, 0.0)
        with gui.add_folder("Run", order=-800):
            self.pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.resume = gui.add_button("Resume", icon=viser.Icon.PLAYER_PLAY)
            self.stop = gui.add_button("Stop session", icon=viser.Icon.PLAYER_STOP)
            self.mode = gui.add_dropdown("Mode", oc.MODES, initial_value="supervised")
            self.acquisition = gui.add_dropdown("Acquisition", ACQUISITION_FUNCTIONS, initial_value="ei")
        with gui.add_folder("View", order=-700):
            self.layer = gui.add_dropdown("Heat-map layer", ("(no step yet)",))
            self.show_cloud = gui.add_checkbox("Observed cloud", True)
        with gui.add_folder("Step-through", order=-600):
            self.step = gui.add_slider("Step", 0, 1, 1, 0)
            self.previous = gui.add_button("Previous step", icon=viser.Icon.ARROW_LEFT)
            self.next = gui.add_button("Next step", icon=viser.Icon.ARROW_RIGHT)
        with gui.add_folder("Inspector", order=-500):
            self.inspector = gui.add_markdown("Click the tissue or the surface to inspect a query point.")

        self._wire()
        if view is not None:
            self.show(view, layer or next(iter(view.layers)))

    def _command(self, make: Callable[[int, int], oc.OperatorCommand]) -> None:
        step = self._view.step if self._view is not None else 0
        self._emit(make(self._client.client_id, step))

    def _wire(self) -> None:
        simple: list[tuple[viser.GuiButtonHandle, type[oc.OperatorCommand]]] = [
            (self.emergency_stop, oc.EmergencyStop), (self.pause, oc.Pause), (self.resume, oc.Resume),
            (self.stop, oc.Stop)]
        for button, kind in simple:
            button.on_click(lambda _e, kind=kind: self._command(kind))  # type: ignore[misc]

        def decide(kind: type[oc.Approve] | type[oc.Skip]) -> None:
            gate = None if self._view is None else self._view.pending_gate
            if gate is not None:  # the gate the operator saw travels with the decision
                self._command(lambda c, s: kind(c, s, gate=gate))

        self.approve.on_click(lambda _e: decide(oc.Approve))
        self.skip.on_click(lambda _e: decide(oc.Skip))

        def user(event: viser.GuiEvent) -> bool:  # server-side assignments (show()) carry no client
            return event.client is not None

        @self.mode.on_update
        def _(event: viser.GuiEvent) -> None:
            if user(event):
                self._command(lambda c, s: oc.SetMode(c, s, mode=self.mode.value))

        @self.acquisition.on_update
        def _(event: viser.GuiEvent) -> None:
            if user(event):
                self._command(lambda c, s: oc.SetAcquisition(c, s, name=self.acquisition.value))

        def plane_changed(event: viser.GuiEvent) -> None:
            if user(event):
                self._command(lambda c, s: oc.AdjustPlane(c, s, angle_rad=math.radians(self.plane_angle.value),
                                                          offset_m=self.plane_offset.value / 1000.0))

        self.plane_angle.on_update(plane_changed)
        self.plane_offset.on_update(plane_changed)

        @self.layer.on_update
        def _(event: viser.GuiEvent) -> None:
            name = self._layer_by_label.get(self.layer.value)
            if user(event) and self._view is not None and name in self._view.layers:
                self._display.set_layer(name)

        @self.show_cloud.on_update
        def _(event: viser.GuiEvent) -> None:
            if user(event):
                self._display.set_cloud_visible(self.show_cloud.value)

        def go_to(target: int) -> None:
            if self._view is not None and 0 <= target <= self._view.newest_step:
                self._command(lambda c, s: oc.ShowStep(c, s, target_step=target))

        @self.step.on_update
        def _(event: viser.GuiEvent) -> None:
            if user(event):
                go_to(int(self.step.value))

        self.previous.on_click(lambda _e: go_to(self._view.step - 1) if self._view is not None else None)
        self.next.on_click(lambda _e: go_to(self._view.step + 1) if self._view is not None else None)

    def show(self, view: ConsoleView, layer: str) -> None:
        """Bring the controls in line with ``view`` (the sliders follow the proposal shown)."""
        self._view = view
        self._layer_by_label = {layer_style(name).label: name for name in view.layers}
        labels = tuple(self._layer_by_label)
        if self.layer.options != labels:
            self.layer.options = labels
        self.select_layer(layer)
        self.step.max = max(view.newest_step, 1)
        self.step.value = view.step  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
        self.previous.disabled = view.step == 0
        self.next.disabled = view.step >= view.newest_step
        if view.mode is not None:
            self.mode.value = view.mode  # type: ignore[misc, assignment]  # viser's value setter; mypy reads it as read-only
        if view.acquisition_function in ACQUISITION_FUNCTIONS:
            self.acquisition.value = view.acquisition_function  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
        self.approve.disabled = self.skip.disabled = view.pending_gate is None
        self.plane_angle.disabled = self.plane_offset.disabled = view.pending_gate != "retraction"
        self.notice.visible = False
        if view.retraction_plane is not None:
            a, b, c = view.retraction_plane
            self.plane_angle.value = round(math.degrees(math.atan2(b, a)), 1)  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
            self.plane_offset.value = float(np.clip(round(c * 1000.0, 1), -150.0, 150.0))  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
        self.proposal.content = _proposal_text(view)
        if self._inspected is not None and self._inspected < view.n_query_points:
            self.inspect(self._inspected)

    def show_refusal(self, reason: str) -> None:
        """Tell the operator why the loop refused this tab's last command (until the next step is shown)."""
        self.notice.content = f"**Refused:** {reason}"
        self.notice.visible = True

    def select_layer(self, name: str) -> None:
        """Show ``name`` as the selected heat-map layer (display only; emits nothing)."""
        self.layer.value = layer_style(name).label  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only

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
            f"**Query point {index}** at ({q[0]:.1f}, {q[1]:.1f}) mm  \n{current}\n\n"
            "| step | mean | std | acq. | votes |\n|---|---|---|---|---|\n" + "\n".join(rows))


def _proposal_text(view: ConsoleView) -> str:
    """What is waiting for approval, in one or two lines."""
    if view.pending_gate == "incision":
        return f"**Incision** of {len(view.incision_candidates)} candidate points (pink)."
    if view.pending_gate == "retraction" and view.retraction_plane is not None:
        a, b, c = view.retraction_plane
        q = "-" if view.acquisition_index is None else str(view.acquisition_index)
        lifted = "" if view.lifted_mask is None else f", {int(np.count_nonzero(view.lifted_mask))} query points lifted"
        return f"**Retraction** at q* = {q}: plane {a:+.3f} x {b:+.3f} y = {c * 1000:.1f} mm{lifted}."
    return "Nothing waiting for approval."


def _fmt(values: np.ndarray | None, index: int) -> str:
    return "-" if values is None or index >= len(values) else f"{float(values[index]):.3f}"
