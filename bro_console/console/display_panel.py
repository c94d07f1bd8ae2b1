"""The display controls: what to draw, where to look, which step.

Nothing here moves the robot. Layer, tissue style and cloud change the shared 3D view (every browser), so
only operators get them; the camera presets and step-through are per browser and every browser gets them,
viewers too: a browser looking at a stored step sees that step alone (its own scene nodes shadow the live
ones), the others stay live. A viewer's clicks still count against the web guard's small message budget.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import viser

from bro_console.console.layers import layer_style
from bro_console.console.panels import proposal_text
from bro_console.console.scene import TISSUE_STYLES
from bro_console.console.view_state import ConsoleView

CAMERA_BUTTONS = (("Operator view (reset)", "operator"), ("Top view", "top"), ("Camera view", "camera"))
"""(label, preset) of the camera buttons (:data:`~bro_console.console.scene.CAMERA_PRESETS`)."""
WINDOW_WIDTH_PX = 340.0
"""Width of the floating Step-through / Inspector window at the 3D view's bottom left (under an operator's
Safety window; clear of the control panel down to a browser 1100 pixels wide), pixels."""
CAMERA_HINTS = {"operator": "Above the tissue, across from the arm.", "top": "Straight down on the tissue.",
                "camera": "From the depth camera, with its field of view: the 3D view then matches the camera "
                          "panel (the picture left)."}


def stored_notice(step: int, live_step: int) -> tuple[str, str]:
    """(title, body) of the notice a tab shows while it looks at stored step ``step``: at the top of its panel
    and over its 3D view."""
    return (f"Viewing stored step {step}: back to live",
            f"Nothing here is live but the camera image (step {live_step} is live; the record keeps no camera "
            "images). Approve, Skip and edits are off in this tab until Back to live, at the top of the panel.")


@dataclass
class DisplayCallbacks:
    """What the display panel calls (they move nothing).

    Attributes:
        set_layer: show heat-map layer ``name`` (every browser).
        set_cloud_visible: show or hide the observed cloud (every browser).
        set_tissue_style: draw the tissue as one of :data:`~bro_console.console.scene.TISSUE_STYLES`.
        show_step: ``show_step(client_id, step)``: this browser shows stored step ``step`` (the live step: back
            to live).
        camera_preset: ``camera_preset(client_id, preset)``: move this browser's camera.
    """

    set_layer: Callable[[str], None]
    set_cloud_visible: Callable[[bool], None]
    set_tissue_style: Callable[[str], None]
    show_step: Callable[[int, int], None]
    camera_preset: Callable[[int, str], None]


class DisplayPanel:
    """The "View" folder and the "Step-through" window (:attr:`window`, its one tab :attr:`review`) of one
    browser tab, and for a viewer the proposal, read-only.

    Args:
        client: the browser's client handle (controls are local to it).
        callbacks: what the controls call.
        view: the view on screen when the panel is built (None: before the first step).
        layer: the heat-map layer shown.
        cloud_visible, tissue_style: the shared view's current display settings.
        shared_controls: include the controls that change every browser's view (layer, tissue, cloud):
            operators only.
    """

    def __init__(self, client: viser.ClientHandle, *, callbacks: DisplayCallbacks, view: ConsoleView | None,
                 layer: str | None, cloud_visible: bool = False, tissue_style: str = "wireframe",
                 shared_controls: bool = True) -> None:
        self._client = client
        self._callbacks = callbacks
        self._layer_by_label: dict[str, str] = {}
        self._live: ConsoleView | None = None
        self.shown: ConsoleView | None = None  # what this tab shows: the live view or a stored step
        self._viewer = not shared_controls
        gui = client.gui
        # At the very top of the panel while this tab shows a stored step (above the status and proposal).
        self.stored_banner = gui.add_markdown("", visible=False, order=-1000)
        self.live = gui.add_button("Back to live", icon=viser.Icon.PLAYER_TRACK_NEXT, color="yellow", visible=False,
                                   order=-999)
        # A viewer reads what the operator is asked to decide (the operator's own panel says it already).
        with gui.add_folder("Proposal (read-only)", order=-900, visible=self._viewer):
            self.proposal = gui.add_markdown("No proposal yet.")
        with gui.add_folder("View", order=-700):
            self.layer = gui.add_dropdown("Heat-map layer", ("(no step yet)",), visible=shared_controls)
            self.tissue = gui.add_dropdown("Tissue", TISSUE_STYLES, initial_value=tissue_style,
                                           visible=shared_controls,
                                           hint="A wireframe keeps the heat map's colours true to the colour bar.")
            self.show_cloud = gui.add_checkbox("Observed cloud", cloud_visible, visible=shared_controls,
                                               hint="The camera's point cloud of the step shown (grey).")
            self.cameras = {preset: gui.add_button(label, icon=viser.Icon.CAMERA, hint=CAMERA_HINTS[preset])
                            for label, preset in CAMERA_BUTTONS}
        # Step-through (and an operator's Inspector, added by the operator panel) in a window of their own at
        # the bottom of the 3D view: in the control panel they sat below the fold at 1600 x 1000.
        self.window = gui.add_panel()
        self.window.float(x=15, y=-15, width=WINDOW_WIDTH_PX)
        self.review = self.window.add_tab("Step-through", viser.Icon.HISTORY)  # an operator's Inspector below
        with self.review:
            self.step = gui.add_slider("Step", 0, 1, 1, 0)
            self.previous = gui.add_button("Previous step", icon=viser.Icon.ARROW_LEFT)
            self.next = gui.add_button("Next step", icon=viser.Icon.ARROW_RIGHT)
            self.where = gui.add_markdown("")
        self._wire()
        if view is not None:
            self.show(view, layer or next(iter(view.layers)))

    def _wire(self) -> None:
        client_id = self._client.client_id

        def user(event: viser.GuiEvent) -> bool:  # server-side assignments (show()) carry no client
            return event.client is not None

        @self.layer.on_update
        def _(event: viser.GuiEvent) -> None:
            name = self._layer_by_label.get(self.layer.value)
            if user(event) and self.shown is not None and name in self.shown.layers:
                self._callbacks.set_layer(name)

        @self.tissue.on_update
        def _(event: viser.GuiEvent) -> None:
            if user(event):
                self._callbacks.set_tissue_style(self.tissue.value)

        @self.show_cloud.on_update
        def _(event: viser.GuiEvent) -> None:
            if user(event):
                self._callbacks.set_cloud_visible(self.show_cloud.value)

        for preset, button in self.cameras.items():
            button.on_click(lambda _e, preset=preset: self._callbacks.camera_preset(client_id, preset))  # type: ignore[misc]

        def go_to(target: int) -> None:
            if self._live is not None and 0 <= target <= self._live.newest_step:
                self._callbacks.show_step(client_id, target)

        @self.step.on_update
        def _(event: viser.GuiEvent) -> None:
            if user(event):
                go_to(int(self.step.value))

        self.previous.on_click(lambda _e: go_to(self.shown.step - 1) if self.shown is not None else None)
        self.next.on_click(lambda _e: go_to(self.shown.step + 1) if self.shown is not None else None)
        self.live.on_click(lambda _e: go_to(self._live.step) if self._live is not None else None)

    def show(self, view: ConsoleView, layer: str, *, live: bool = True) -> None:
        """Bring the controls in line with ``view`` (the live view, or with ``live=False`` a stored step this
        tab is looking at)."""
        if live:
            self._live = view
            if self.shown is not None and self.shown.stored:
                view = self.shown  # this tab keeps its stored step; only the slider's range grows
        self.shown = view
        if self._viewer:
            self.proposal.content = f"_Only the operator can approve or skip._  \n{proposal_text(view)}"
        newest = self._live.newest_step if self._live is not None else view.newest_step
        self._layer_by_label = {layer_style(name).label: name for name in view.layers}
        labels = tuple(self._layer_by_label)
        if self.layer.options != labels:
            self.layer.options = labels
        self.select_layer(layer)
        self.step.max = max(newest, 1)
        self.step.value = view.step  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
        self.previous.disabled = view.step == 0
        self.next.disabled = view.step >= newest
        self.live.visible = self.stored_banner.visible = view.stored
        self.where.content = (f"Showing **stored step {view.step}** (nothing re-run); step {newest} is live. "
                              "Other browsers are not affected." if view.stored else "Showing the live step.")
        if view.stored:
            title, body = stored_notice(view.step, newest)
            self.stored_banner.content = f"**{title}** - {body}"

    @property
    def own_controls(self) -> tuple[viser.GuiInputHandle | viser.GuiButtonHandle, ...]:
        """The controls that change only this tab's view (step-through, camera presets)."""
        return (self.step, self.previous, self.next, self.live, *self.cameras.values())

    def back_to_live(self) -> None:
        """This tab returns to the live view."""
        if self.shown is not None and self.shown.stored:
            self.shown = None
        if self._live is not None:
            self.show(self._live, self._layer_by_label.get(self.layer.value) or next(iter(self._live.layers)))

    def select_layer(self, name: str) -> None:
        """Show ``name`` as the selected heat-map layer (display only)."""
        self.layer.value = layer_style(name).label  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only

    def set_cloud(self, visible: bool) -> None:
        """Show the shared cloud setting."""
        self.show_cloud.value = visible  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only

    def set_tissue(self, style: str) -> None:
        """Show the shared tissue style."""
        self.tissue.value = style  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
