"""How each heat-map layer is coloured, and its colour-bar legend (a small matplotlib-rendered image)."""

from __future__ import annotations

import functools
import io
from dataclasses import dataclass

import numpy as np

from bro_console.console import view_state as vs
from bro_console.loop.array_types import Colors, Floats, Image

UNITS = ("percent", "yes/no", "number")
"""How a layer's value reads (:attr:`LayerStyle.unit`)."""


@dataclass(frozen=True)
class LayerStyle:
    """Colouring of one heat-map layer.

    Attributes:
        label: human-readable name shown in the selector and on the legend.
        colormap: matplotlib colormap name.
        vmin, vmax: the colour range; None means the layer's own minimum / maximum at this step.
        info: what the layer means, in the surgeon's words (the legend says it under the colour bar).
        unit: how one value reads (:data:`UNITS`): "percent" (0..1 as 0 % to 100 %), "yes/no" (0 or 1) or
            "number".
    """

    label: str
    colormap: str
    vmin: float | None = None
    vmax: float | None = None
    info: str = ""
    unit: str = "number"

    def __post_init__(self) -> None:
        if self.unit not in UNITS:
            raise ValueError(f"unit must be one of {UNITS}, got {self.unit!r}")

    def format(self, value: float) -> str:
        """One value as the inspector shows it: "73 %", "yes", "0.12"."""
        if self.unit == "percent":
            return f"{100.0 * value:.0f} %"
        if self.unit == "yes/no":
            return "yes" if value >= 0.5 else "no"
        return f"{value:.3g}"


LAYER_STYLES: dict[str, LayerStyle] = {
    vs.POSTERIOR_MEAN: LayerStyle(
        "Chance attached (map)", "viridis", 0.0, 1.0,
        "The map's chance that the tissue is still attached at each point, from every camera frame so far: "
        "0 loose, 1 attached, 0.5 not known yet.", unit="percent"),
    vs.POSTERIOR_STD: LayerStyle(
        "Uncertainty of the map", "magma", 0.0, 0.5,
        "How unsure the map is at each point: 0 sure, 0.5 a coin toss. The next target q* is often where "
        "this is high."),
    vs.ACQUISITION: LayerStyle(
        "Worth looking at (target score)", "plasma", None, None,
        "How much uncovering each point would teach the map; q* is where it is highest (scaled to this "
        "step's range)."),
    vs.CLASSIFIER_VOTES: LayerStyle(
        "Seen attached this step", "viridis", 0.0, 1.0,
        "The share of the image classifiers that saw the tissue attached in this step's camera frame (0 where "
        "the camera could not see).", unit="percent"),
    vs.OCCLUSION: LayerStyle(
        "Hidden from the camera", "Greys", 0.0, 1.0,
        "Dark where the camera could not see the surface in this step's frame (tissue or the arm in the way).",
        unit="yes/no"),
    vs.GROUND_TRUTH: LayerStyle(
        "True attachment (simulation only)", "Reds", 0.0, 1.0,
        "The simulator's truth: red where the tissue is attached (never shown to the planner).", unit="yes/no"),
}


def layer_style(name: str) -> LayerStyle:
    """The style of a layer; a layer without a registered style is auto-scaled viridis."""
    return LAYER_STYLES.get(name, LayerStyle(name.replace("_", " ").capitalize(), "viridis"))


def color_range(style: LayerStyle, values: Floats) -> tuple[float, float]:
    """(vmin, vmax) for ``values`` (N,) under ``style``; a constant layer gets a unit-wide range."""
    lo = float(np.min(values)) if style.vmin is None else style.vmin
    hi = float(np.max(values)) if style.vmax is None else style.vmax
    if hi - lo < 1e-12:
        hi = lo + 1.0
    return lo, hi


def colorize(style: LayerStyle, values: Floats) -> Colors:
    """(N, 3) uint8 RGB colours of ``values`` (N,) under ``style``."""
    import matplotlib

    lo, hi = color_range(style, values)
    rgba = matplotlib.colormaps[style.colormap](np.clip((np.asarray(values) - lo) / (hi - lo), 0.0, 1.0))
    return (rgba[:, :3] * 255).round().astype(np.uint8)


def colorbar_image(style: LayerStyle, values: Floats, *, width_px: int = 320, height_px: int = 72) -> Image:
    """A horizontal colour bar with ticks and the layer's label.

    Rendering costs tens of milliseconds, so images are cached per (style, range rounded to 3 significant
    digits, size): fixed-range layers render once, auto-scaled ones once per distinct range.

    Args:
        style: the layer's style.  values: (N,) the layer's values (for auto-scaled ranges).
        width_px, height_px: image size in pixels.

    Returns:
        (height_px, width_px, 3) uint8 RGB image (read-only: shared by the cache).
    """
    lo, hi = (float(f"{x:.3g}") for x in color_range(style, values))
    return _render_colorbar(style, lo, hi, width_px, height_px)


@functools.lru_cache(maxsize=64)
def _render_colorbar(style: LayerStyle, lo: float, hi: float, width_px: int, height_px: int) -> Image:
    import matplotlib
    from matplotlib.colorbar import ColorbarBase
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    dpi = 100
    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    ax = fig.add_axes((0.09, 0.36, 0.82, 0.28))  # room either side for the end ticks' labels
    ColorbarBase(ax, cmap=matplotlib.colormaps[style.colormap], norm=Normalize(lo, hi), orientation="horizontal")
    ax.xaxis.set_major_locator(MaxNLocator(5))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _pos: f"{x:.3g}"))
    ax.tick_params(labelsize=8, length=2, pad=1)
    ax.set_title(style.label, fontsize=9, pad=4)
    buf = io.BytesIO()
    fig.savefig(buf, format="rgba", dpi=dpi)
    w, h = (int(round(x)) for x in fig.canvas.get_width_height())
    image = np.frombuffer(buf.getvalue(), dtype=np.uint8).reshape(h, w, 4)[:, :, :3].copy()
    image.setflags(write=False)
    return image
