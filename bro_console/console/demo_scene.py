"""The scene of an exported step-through demo: the console's scene plus a step caption and a legend.

Viser's static player replays scene messages only (no GUI panel) against a time slider, so everything a
viewer needs to read a demo is drawn as scene nodes: a caption label above the tissue (the step number and
its status, one node updated in place each step) and a legend column right of the tissue, with one real
glyph per entry in the colours the demo draws and the posterior-mean colour bar (0..1).

This module wraps :class:`~bro_console.console.scene.ConsoleScene` through its public API only (options and
``draw``): it hands the scene each step's cloud in :data:`PALETTE`'s grey and moves the initial camera so the
legend is framed too; every other glyph is drawn by the console's own scene code.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import viser
import viser.transforms as vtf

from bro_console.console import geometry, palette
from bro_console.console.layers import colorbar_image, layer_style
from bro_console.console.scene import ConsoleScene, SceneOptions
from bro_console.console.view_state import POSTERIOR_MEAN, ConsoleView
from bro_console.loop.array_types import Floats


@dataclass(frozen=True)
class DemoPalette:
    """Glyph colours of an exported demo (RGB, 0..255): the console's (:mod:`bro_console.console.palette`)."""

    acquisition_point: tuple[int, int, int] = palette.GOLD
    lifted_region: tuple[int, int, int] = palette.LIFT_BLUE
    incision_candidates: tuple[int, int, int] = palette.CANDIDATE_MAGENTA
    cut_discs: tuple[int, int, int] = palette.CUT_RED
    observed_cloud: tuple[int, int, int] = palette.CLOUD_GREY
    tissue: tuple[int, int, int] = palette.TISSUE_COLOR


PALETTE = DemoPalette()
CLOUD_POINT_SIZE_M = 0.0007
CLOUD_MAX_POINTS = 3000
"""A demo draws each step's cloud with points of this size (metres), every k-th point up to this many: the
console's 1.5 mm points over the ~13k points of a lifted flap make an opaque wall that hides the map."""
EYE_OFFSET = np.array([0.0, -0.6, 0.72])
"""Initial camera position relative to its target, in units of the framed extent: front (-y), ~50 deg up."""
CAPTION_NODE = "/demo/caption"
LEGEND_ROOT = "/demo/legend"
LEGEND_TEXT: dict[str, str] = {
    "acquisition_point": "gold star: q*, the point to expose next",
    "lifted_region": "blue outline and region: the side that lifts",
    "incision_candidates": "magenta points: incision candidates",
    "cut_discs": "dark-red rings: discs cut so far",
    "observed_cloud": "grey points: the cloud the camera saw this step (lifted tissue)",
    "tissue": "salmon wireframe: the tissue surface",
    "heat_map": "heat map on the surface: chance the tissue is attached there, 0 to 1",
}
"""Legend entry name -> its text; every entry is a label node ``LEGEND_ROOT/<name>/text``."""


class DemoScene:
    """Draws stored steps for a recording: the console's scene, the step caption and the legend.

    Args:
        server: the (headless) viser server whose scene is being recorded.
    """

    def __init__(self, server: viser.ViserServer) -> None:
        self._server = server
        self._scene = ConsoleScene(server, options=SceneOptions(environment_map=None, show_cloud=True,
                                                               cloud_point_size=CLOUD_POINT_SIZE_M))
        self._caption: viser.LabelHandle | None = None

    def draw(self, view: ConsoleView, caption: str) -> None:
        """Show one step: its scene (one observed cloud, replaced in place) and its caption.

        Args:
            view: the stored step (its cloud is drawn every :func:`cloud_stride`-th point, in grey).
            caption: the caption's text (step number first; may span lines).
        """
        cloud = None if view.cloud_points is None else view.cloud_points[::cloud_stride(len(view.cloud_points))]
        grey = None if cloud is None else np.tile(np.array(PALETTE.observed_cloud, dtype=np.uint8), (len(cloud), 1))
        first = self._caption is None
        self._scene.draw(dataclasses.replace(view, cloud_points=cloud, cloud_colors=grey), layer=POSTERIOR_MEAN)
        if self._caption is None:
            lo, hi, z_top = _extent(view)
            self._caption = self._server.scene.add_label(
                CAPTION_NODE, caption, position=(float(lo[0]), float(hi[1]) + 0.01, z_top + 0.03),
                anchor="bottom-left", font_screen_scale=1.3)
        else:
            self._caption.text = caption
        if first:
            self._draw_legend(view)

    def _draw_legend(self, view: ConsoleView) -> None:
        """A column of glyph + text rows right of the tissue, ending with the colour bar; frames the camera."""
        s = self._server.scene
        lo, hi, _ = _extent(view)
        extent = float(np.max(hi - lo))
        z0 = float(view.query_points[:, 2].mean()) + 0.001
        spacing = geometry.grid_spacing(view.query_points)
        size = 0.06 * extent
        x = float(hi[0]) + 0.12 * extent
        rows = list(LEGEND_TEXT)
        step = (float(hi[1] - lo[1]) + 0.1 * extent) / len(rows)
        centre = {name: np.array([x + size / 2, float(hi[1]) - i * step, z0]) for i, name in enumerate(rows)}

        def swatch(name: str) -> str:
            return f"{LEGEND_ROOT}/{name}/glyph"

        star_v, star_f = geometry.star_mesh(size / 2, thickness=0.002)
        s.add_mesh_simple(swatch("acquisition_point"), (star_v + centre["acquisition_point"]).astype(np.float32),
                          star_f, color=PALETTE.acquisition_point, flat_shading=True, cast_shadow=False,
                          receive_shadow=False)
        square = centre["lifted_region"] + np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) * size / 2
        s.add_mesh_simple(f"{swatch('lifted_region')}_fill", square.astype(np.float32), geometry.fan_triangles(4),
                          color=(150, 200, 255), opacity=0.35, side="double", cast_shadow=False,
                          receive_shadow=False)
        s.add_line_segments(swatch("lifted_region"), np.stack([square, np.roll(square, -1, axis=0)], axis=1),
                            PALETTE.lifted_region, thickness=3.0, thickness_units="screen")
        offsets = np.linspace(-size / 2, size / 2, 3)
        dots = np.array([[dx, dy, 0.0] for dx in offsets for dy in offsets])
        s.add_point_cloud(swatch("incision_candidates"), (dots + centre["incision_candidates"]).astype(np.float32),
                          PALETTE.incision_candidates, point_size=0.4 * spacing, point_shape="circle",
                          point_shading="flat", precision="float32")
        s.add_line_segments(swatch("cut_discs"), geometry.ring_segments(centre["cut_discs"][None], np.array([size / 2])),
                            PALETTE.cut_discs, thickness=3.0, thickness_units="screen")
        cloud = np.random.default_rng(0).uniform(-size / 2, size / 2, (60, 3)) * [1, 1, 0] + centre["observed_cloud"]
        s.add_point_cloud(swatch("observed_cloud"), cloud.astype(np.float32), PALETTE.observed_cloud,
                          point_size=CLOUD_POINT_SIZE_M, point_shape="circle", precision="float32")
        shell = centre["tissue"] + np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) * size / 2
        s.add_mesh_simple(swatch("tissue"), shell.astype(np.float32), geometry.fan_triangles(4), color=PALETTE.tissue,
                          opacity=0.45, side="double", cast_shadow=False, receive_shadow=False)
        # The colour bar stands tilted towards the default camera (elevation ~50 deg) so its ticks stay legible;
        # a viser image's rows run along -y (camera convention), hence the extra half turn.
        bar = colorbar_image(layer_style(POSTERIOR_MEAN), np.zeros(1))
        width = 0.45 * extent
        tilt = vtf.SO3.from_x_radians(float(np.arctan2(-EYE_OFFSET[1], EYE_OFFSET[2])) + np.pi)
        s.add_image(swatch("heat_map"), bar, width, width * bar.shape[0] / bar.shape[1], format="png",
                    position=tuple(centre["heat_map"] + [width / 2 - size / 2, -0.6 * step, 0.01]),
                    wxyz=tilt.wxyz, cast_shadow=False, receive_shadow=False)
        for name, text in LEGEND_TEXT.items():
            s.add_label(f"{LEGEND_ROOT}/{name}/text", text, position=tuple(centre[name] + [0.7 * size, 0.0, 0.0]),
                        anchor="center-left")
        self._frame_camera(lo, np.array([x + 0.6 * extent, float(hi[1])]), z0)

    def _frame_camera(self, lo: Floats, hi: Floats, z0: float) -> None:
        """Look from the front (-y) and above at the box ``lo`` (2,) .. ``hi`` (2,) metres: tissue and legend."""
        extent = float(np.max(hi - lo))
        target = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z0])
        cam = self._server.initial_camera
        cam.look_at = tuple(target)
        cam.position = tuple(target + EYE_OFFSET * extent)
        cam.up = (0.0, 0.0, 1.0)


def cloud_stride(n_points: int) -> int:
    """Every how many points of an ``n_points`` cloud a demo draws (at most :data:`CLOUD_MAX_POINTS`)."""
    return max(1, -(-n_points // CLOUD_MAX_POINTS))


def _extent(view: ConsoleView) -> tuple[Floats, Floats, float]:
    """xy bounding box (lo (2,), hi (2,)) of the query grid and the tissue, and the tissue's top z, metres."""
    xy = np.vstack([view.query_points[:, :2], view.tissue_vertices[:, :2]])
    return xy.min(axis=0), xy.max(axis=0), float(view.tissue_vertices[:, 2].max())
