"""The console's glyphs: one colour per meaning, and the legend that names them.

Every colour here is used by exactly one kind of thing, and none of them occurs in the heat-map colour maps
(viridis, magma, plasma) at full saturation, so a glyph never reads as a map value.
"""

from __future__ import annotations

from dataclasses import dataclass

RGB = tuple[int, int, int]

GOLD: RGB = (255, 196, 0)
"""q*, the acquisition point: the query point the next retraction is to expose."""
GRASP_GREEN: RGB = (0, 200, 90)
"""The grasp point and the pull arrow of the proposed retraction."""
LIFT_BLUE: RGB = (70, 140, 255)
"""The region the retraction lifts (bounded by the tissue) and its hinge line."""
CANDIDATE_MAGENTA: RGB = (255, 0, 255)
"""Incision candidates: the points Approve at an incision gate cuts."""
CUT_RED: RGB = (150, 0, 30)
"""Rings of the attachment discs already cut."""
MISSED_ORANGE: RGB = (255, 90, 0)
"""The q* the last retraction did not expose, in the camera image (a cross)."""
TOOL_CYAN: RGB = (0, 220, 255)
"""The tool tip where the camera-arm registration puts it, in the camera image (dVRK only)."""
HALO_DARK: RGB = (25, 25, 35)
"""The dark halo around q* (and the grasp point) that keeps it visible over any colour, magenta included."""
CLOUD_GREY: RGB = (110, 110, 110)
"""The observed point cloud of this step (off by default)."""
TISSUE_COLOR: RGB = (214, 150, 128)
SURFACE_COLOR: RGB = (196, 200, 206)
ARM_COLOR: RGB = (170, 175, 185)


@dataclass(frozen=True)
class LegendEntry:
    """One glyph of the 3D view: its symbol, colour and what it means."""

    symbol: str
    color: RGB
    name: str
    meaning: str


LEGEND: tuple[LegendEntry, ...] = (
    LegendEntry("\u2605", GOLD, "gold star", "q*, the target to uncover"),
    LegendEntry("\u25cf", GRASP_GREEN, "green ball, arrow", "the grasp and the pull"),
    LegendEntry("\u25a0", LIFT_BLUE, "blue", "what lifts, its hinge line, its folded shape"),
    LegendEntry("\u25cf", CANDIDATE_MAGENTA, "magenta", "incision candidates (what Approve cuts)"),
    LegendEntry("\u25cb", CUT_RED, "dark-red rings", "attachment discs already cut"),
    LegendEntry("\u00b7", CLOUD_GREY, "grey points", "the camera's cloud (View: Observed cloud)"),
    LegendEntry("\u25a6", TISSUE_COLOR, "wireframe", "the tissue, over the heat map"),
)


def css(color: RGB) -> str:
    """``rgb(r, g, b)`` for HTML."""
    return f"rgb({color[0]}, {color[1]}, {color[2]})"


def legend_html() -> str:
    """The legend as a small HTML table (viser's ``add_html``; inline styles are allowed by the console's CSP)."""
    rows = "".join(
        f'<tr><td style="color:{css(e.color)};font-size:1.3em;padding-right:6px">{e.symbol}</td>'
        f"<td><b>{e.name}</b>: {e.meaning}</td></tr>" for e in LEGEND)
    return f'<table style="font-size:0.8em;line-height:1.15">{rows}</table>'
