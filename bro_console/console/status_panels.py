"""The server-scoped, read-only panels every browser sees: status and progress, the legend, the camera
image and the arm's state, and the metrics over the steps.

Nothing here takes input; the controller feeds them (``show``, ``progress``, ``show_frame``, ``show_arm``).
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import viser
from viser import uplot

from bro_console.console.layers import colorbar_image, layer_style
from bro_console.console.palette import legend_html
from bro_console.console.shortcuts import EMERGENCY_STOP
from bro_console.console.view_state import ConsoleView
from bro_console.loop.array_types import Image
from bro_console.loop.port import ArmReadout

AUTONOMOUS_BANNER = ('<div style="background:#c62828;color:#fff;font-weight:bold;padding:8px 10px;border-radius:4px;'
                     'text-align:center">AUTONOMOUS: the robot executes every retraction and incision without '
                     f'asking. Pause, or {EMERGENCY_STOP.label}, to stop it.</div>')
"""The autonomous-mode banner (inline styles only: the page's CSP allows no script)."""


@dataclass(frozen=True)
class StepMetricsRow:
    """The metrics of one step the status panel plots (None where unknown)."""

    auprc: float | None
    discs_left: int | None
    entropy_bits: float | None

    @classmethod
    def of(cls, view: ConsoleView) -> "StepMetricsRow":
        return cls(view.auprc, view.discs_left, view.map_entropy_bits)


class StatusPanel:
    """The status line, a progress bar for the stage running, the legend (glyphs, colour bar and what the
    layer shown means), the metrics over the steps (AUPRC and discs left in simulation, map entropy) and the
    autonomous-mode banner.

    Args:
        server: the viser server (every browser sees this panel).
    """

    def __init__(self, server: viser.ViserServer) -> None:
        # A window of its own at the top of the 3D view, for every tab, while the robot acts on its own: the
        # control panel scrolls, this does not.
        self.autonomous_banner = server.gui.add_panel(visible=False)
        with self.autonomous_banner.add_tab("Autonomous", viser.Icon.ROBOT):
            server.gui.add_html(AUTONOMOUS_BANNER)
        self.autonomous_banner.float(x=370, y=15, width=440)  # clear of viser's notices at the top left
        with server.gui.add_folder("Status", order=-950):
            self.status = server.gui.add_markdown("Waiting for the first step.")
            self.stage = server.gui.add_markdown("", visible=False)
            self.progress = server.gui.add_progress_bar(0.0, animated=True, visible=False)
        self.panel = server.gui.add_panel()  # docked left of the 3D view, under the camera; the arm's tabs too
        with self.panel.add_tab("Legend", viser.Icon.MAP):
            self.legend = server.gui.add_image(np.full((72, 320, 3), 255, dtype=np.uint8), format="png")
            self.layer_info = server.gui.add_html("")
            self.glyphs = server.gui.add_html(legend_html())
        with server.gui.add_folder("Metrics over steps", order=20, expand_by_default=False):
            self.metrics = server.gui.add_uplot(
                (np.zeros(1), np.zeros(1), np.zeros(1)),
                (uplot.Series(label="step"),
                 uplot.Series(label="map accuracy (AUPRC, simulation)", stroke="#1f77b4", width=2),
                 uplot.Series(label="map uncertainty (bits)", stroke="#d62728", width=2)),
                scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(range=(0.0, 1.0))},
                aspect=1.6)
            self.discs = server.gui.add_markdown("")
        self._legend_shown: Image | None = None

    def show(self, view: ConsoleView, layer: str, history: Mapping[int, StepMetricsRow]) -> None:
        """Show the status of ``view``, the legend of ``layer`` (a key of ``view.layers``) and ``history``."""
        self.autonomous_banner.visible = view.mode == "autonomous" and not (view.finished or view.emergency_stopped)
        line = f"**Step {view.step}**" + (" (live)" if view.step == view.newest_step else f" of {view.newest_step}")
        self.status.content = f"{line}  \n{view.status}" if view.status else line
        values = view.layers[layer]
        style = layer_style(layer)
        legend = colorbar_image(style, values)
        if legend is not self._legend_shown:  # cached images are shared: identity means unchanged
            self.legend.image = legend
            self._legend_shown = legend
        prior = " <b>Before the first camera frame:</b> the map assumes no structure yet." if view.prior else ""
        self.layer_info.content = (f'<div style="font-size:0.8em;line-height:1.2">{html.escape(style.info)} This '
                                   f"step: {float(np.min(values)):.3g} to {float(np.max(values)):.3g}.{prior}</div>")
        steps = sorted(history)
        rows = [history[s] for s in steps]
        self.metrics.data = (np.array(steps, dtype=np.float64),
                             np.array([np.nan if r.auprc is None else r.auprc for r in rows]),
                             np.array([np.nan if r.entropy_bits is None else r.entropy_bits for r in rows]))
        discs = [f"{s}: {r.discs_left}" for s, r in zip(steps, rows) if r.discs_left is not None]
        self.discs.content = ("Attached discs left, per step: " + ", ".join(discs)) if discs else ""

    def show_progress(self, stage: str | None, elapsed_s: float, fraction: float | None = None) -> None:
        """For how long the stage running has run (None: nothing running: hidden; the status line above names
        the stage). ``fraction`` in [0, 1] fills the bar (a retraction's load steps); without it the bar is
        full and animated."""
        if stage is None:
            self.stage.visible = self.progress.visible = False
            return
        done = "" if fraction is None else f", {100 * fraction:.0f} % done"
        self.stage.content = f"_{elapsed_s:.1f} s so far{done}_"
        self.progress.value = 100.0 if fraction is None else float(np.clip(100 * fraction, 0, 100))  # type: ignore[misc]  # viser's value setter; mypy reads it as read-only
        self.stage.visible = self.progress.visible = True


class SummaryPanel:
    """The end-of-run summary, first in the control panel once the run has finished: steps, discs, time,
    decisions, and a button that downloads the run's record (see :mod:`~bro_console.console.run_summary`).

    Args:
        server: the viser server (every browser sees the summary; the caller decides who may download).
    """

    def __init__(self, server: viser.ViserServer) -> None:
        with server.gui.add_folder("Run summary", order=-990, visible=False) as self.folder:
            self.text = server.gui.add_markdown("")
            self.download = server.gui.add_button("Download the run's record", icon=viser.Icon.DOWNLOAD,
                                                  hint="Every step of this run as one JSON file (operators only).")

    def show(self, text: str) -> None:
        """Show the summary ``text`` (markdown)."""
        self.text.content = text
        self.folder.visible = True


class CameraPanel:
    """The latest camera frame: RGB with q* (gold ring) and the incision candidates (magenta) projected,
    and the depth image colour-mapped (near blue, far red; black: no return)."""

    def __init__(self, server: viser.ViserServer) -> None:
        self.panel = server.gui.add_panel()  # docked left of the 3D view
        blank = np.full((60, 160, 3), 235, dtype=np.uint8)
        with self.panel.add_tab("Camera", viser.Icon.CAMERA):
            self.image = server.gui.add_image(blank, format="jpeg", jpeg_quality=85, visible=False)
            self.caption = server.gui.add_markdown("No frame yet: the first comes with the first observation.")
        with self.panel.add_tab("Depth", viser.Icon.RULER_MEASURE):
            self.depth = server.gui.add_image(blank, format="jpeg", jpeg_quality=85)
            server.gui.add_markdown("Depth: blue near, red far, black no return.")
        self.shown = 0

    def show(self, rgb: Image, depth: Image, caption: str) -> None:
        """Show ``rgb`` and ``depth`` ((h, w, 3) uint8 each) with ``caption``."""
        self.image.image = rgb
        self.depth.image = depth
        self.image.visible = True
        self.caption.content = caption
        self.shown += 1


class ArmPanel:
    """The arm's state, colour-coded like the dVRK console: joints against their limits, tool tip in mm,
    jaw, operating state and the last fault.

    Args:
        server: the viser server.
        panel: the window whose tabs "Arm" and "Registration" are added (the legend's: at 1600 x 1000 a third
            window in the left column left the legend too little height to be read without scrolling).
    """

    def __init__(self, server: viser.ViserServer, *, panel: viser.PanelHandle) -> None:
        self.panel = panel
        with self.panel.add_tab("Arm", viser.Icon.ROBOT):
            self.table = server.gui.add_html("<i>No reading yet.</i>")
        with self.panel.add_tab("Registration", viser.Icon.TARGET):
            self.registration = server.gui.add_markdown("")
        self.readout: ArmReadout | None = None

    def show_registration(self, text: str) -> None:
        """The Registration tab's text (markdown)."""
        self.registration.content = text

    def show(self, readout: ArmReadout) -> None:
        """Show ``readout``."""
        self.readout = readout
        self.table.content = arm_html(readout)


def _state_colour(state: str) -> str:
    if state.startswith(("ENABLED", "HOLDING")):
        return "#1a7f37"
    if state.startswith(("E-STOP", "FAULT", "NO DATA")):
        return "#c62828"
    return "#b26a00"


def arm_html(r: ArmReadout) -> str:
    """The arm panel's HTML: one row per joint (value, limits, a bar green inside / orange within 5 % of
    a limit / red outside), then tool tip, jaw, state and fault."""
    rows = []
    for i, name in enumerate(r.joint_names):
        lo, hi = float(r.lower[i]), float(r.upper[i])
        if r.joints is None:
            rows.append(f"<tr><td>{name}</td><td colspan=2>-</td></tr>")
            continue
        q = float(r.joints[i])
        frac = (q - lo) / (hi - lo) if hi > lo else 0.5
        colour = "#c62828" if not 0.0 <= frac <= 1.0 else ("#b26a00" if min(frac, 1 - frac) < 0.05 else "#1a7f37")
        value = f"{q:.4f} m" if r.prismatic[i] else f"{q:.4f} rad ({math.degrees(q):.1f}&deg;)"
        bar = (f'<div style="width:70px;height:7px;background:#ddd"><div style="width:{70 * min(max(frac, 0), 1):.0f}px;'
               f'height:7px;background:{colour}"></div></div>')
        rows.append(f'<tr><td>{name}</td><td data-joint="{name}" style="text-align:right">{value}</td><td>{bar}</td></tr>')
    tool = "-"
    if r.tool_to_scene is not None:
        x, y, z = (r.tool_to_scene[:3, 3] * 1000.0).tolist()
        tool = f"({x:.1f}, {y:.1f}, {z:.1f}) mm"
    jaw = "-" if r.jaw_rad is None else f"{math.degrees(r.jaw_rad):.1f}&deg;"
    fault = (f'<div style="color:#c62828"><b>Last fault:</b> {r.fault}</div>' if r.fault else "")
    return (f'<div style="font-size:0.8em"><div><b>State:</b> <span style="color:{_state_colour(r.state)};'
            f'font-weight:bold">{r.state}</span></div>'
            f"<div><b>Tool tip:</b> {tool} (scene) &middot; <b>jaw</b> {jaw}</div>{fault}"
            f'<table style="width:100%">{"".join(rows)}</table></div>')


def dock_left_column(camera: CameraPanel, status: StatusPanel, width_px: float = 340.0) -> None:
    """Dock the camera window and the legend's (with the arm's tabs) as one column left of the 3D view."""
    camera.panel.dock_left()
    status.panel.dock_below(camera.panel)
    for panel in (camera.panel, status.panel):
        panel.set_width(width_px)
