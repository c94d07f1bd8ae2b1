"""Draws a :class:`ConsoleView` into a viser scene and updates it in place.

Every element is created on the first :meth:`ConsoleScene.draw` and afterwards only has its properties
reassigned (vertices, points, colours, poses, visibility), inside ``server.atomic()`` so browsers never show a
half-updated step. The scene is server-scoped: every connected browser (operator or viewer) sees the same
thing. This module draws and nothing else: no controls, no robot.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np
import viser
import viser.transforms as vtf

from bro_console.console import geometry
from bro_console.core.retraction import RetractionPlane, goal_shape
from bro_console.console.layers import colorize, layer_style
from bro_console.console.palette import (ARM_COLOR, CANDIDATE_MAGENTA, CLOUD_GREY, CUT_RED, GOLD, GRASP_GREEN,
                                         HALO_DARK, LIFT_BLUE, SURFACE_COLOR, TISSUE_COLOR)
from bro_console.console.view_state import POSTERIOR_MEAN, ArmLinkMesh, ConsoleView
from bro_console.loop.array_types import Colors, Floats, Indices

TISSUE_STYLES = ("wireframe", "translucent", "hidden")
"""How the tissue is drawn over the heat map: a wireframe keeps the map's colours true to the colour bar."""

FRAMED_PRESETS = ("operator", "top")
CAMERA_PRESETS = (*FRAMED_PRESETS, "camera")
"""Where a tab's camera can be put: above the tissue across from the arm, straight down, or the depth camera's
own viewpoint (what the camera panel shows)."""

PANEL_SHIFT = 0.18
"""The framed presets look this many tissue extents right of the tissue's centre, so the tissue sits in the
part of the 3D view the floating control panel leaves free."""

PickCallback = Callable[[int, int], None]
"""Called as ``callback(client_id, query_index)`` when a browser clicks the tissue or the surface."""


@dataclass
class SceneOptions:
    """Appearance of the console scene.

    Attributes:
        tissue_opacity: opacity of the tissue mesh (translucent so the map on S below shows through).
        cloud_point_size: observed-cloud point size, metres.
        environment_map: viser HDRI name, or None for plain lights (use None in tests: software WebGL).
        show_cloud: whether the observed cloud starts visible (see :meth:`ConsoleScene.set_cloud_visible`).
        tissue_style: one of :data:`TISSUE_STYLES`.
    """

    tissue_opacity: float = 0.45
    cloud_point_size: float = 0.0015
    environment_map: str | None = None
    show_cloud: bool = False
    tissue_style: str = "wireframe"


@dataclass
class SceneHandles:
    """The viser handles of every element the scene draws."""

    surface: viser.MeshHandle
    tissue: viser.MeshHandle
    tissue_wireframe: viser.MeshHandle
    cloud: viser.PointCloudHandle
    heat_map: viser.ImageHandle
    lifted_region: viser.MeshHandle
    lifted_outline: viser.LineSegmentsHandle
    hinge: viser.MeshHandle
    goal_ghost: viser.MeshHandle
    star: viser.MeshHandle
    star_halo: viser.MeshHandle
    star_stem: viser.LineSegmentsHandle
    star_label: viser.LabelHandle
    star_leader: viser.LineSegmentsHandle
    grasp: viser.IcosphereHandle
    grasp_label: viser.LabelHandle
    pull_arc: viser.LineSegmentsHandle
    pull_arrow: viser.ArrowsHandle
    incision_candidates: viser.PointCloudHandle
    cut_discs: viser.LineSegmentsHandle
    camera: viser.CameraFrustumHandle
    arm_links: dict[str, viser.MeshHandle]

    def all(self) -> list[viser.SceneNodeHandle]:
        """Every handle (for removal)."""
        fixed = [getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "arm_links"]
        return [*fixed, *self.arm_links.values()]


_EMPTY_POINT = np.zeros((1, 3), dtype=np.float32)
_EMPTY_SEGMENT = np.zeros((1, 2, 3), dtype=np.float32)
_DEGENERATE_VERTS = np.zeros((3, 3), dtype=np.float32)
_DEGENERATE_FACES = np.array([[0, 1, 2]], dtype=np.int32)


class ConsoleScene:
    """The console's 3D view: tissue, resection surface, observed cloud, heat map, q*, the retraction's grasp,
    pull and lifted region, incision candidates, cut discs, camera and arm.

    Args:
        server: the viser server.
        options: appearance.
        scene: where to draw: the server's scene (every browser; the default) or one client's scene. A
            client's nodes carry the same names as the server's and so shadow them for that client only
            (viser's scoping): a client stepping through stored steps sees its own step, the others the
            live one.
        clickable: forward clicks on the tissue and the surface to :meth:`on_pick` callbacks.
    """

    def __init__(self, server: viser.ViserServer, *, options: SceneOptions | None = None,
                 scene: viser.SceneApi | None = None, clickable: bool = True) -> None:
        self._server = server
        self._scene = server.scene if scene is None else scene
        self._clickable = clickable
        self._options = options or SceneOptions()
        if self._options.tissue_style not in TISSUE_STYLES:
            raise ValueError(f"tissue_style must be one of {TISSUE_STYLES}, got {self._options.tissue_style!r}")
        self._show_cloud = self._options.show_cloud
        self._tissue_style = self._options.tissue_style
        self._view: ConsoleView | None = None
        self._layer: str | None = None
        self._handles: SceneHandles | None = None
        self._pick_callbacks: list[PickCallback] = []
        self._raster: tuple[Indices, Floats, Floats, Floats] | None = None
        self._heat_colors: Colors | None = None
        self._arm_meshes: dict[str, tuple[int, int]] = {}
        if scene is None:
            server.scene.configure_environment_map(self._options.environment_map)  # type: ignore[arg-type]  # a viser HDRI name, checked by viser
            server.scene.configure_default_lights(True, cast_shadow=False)

    @property
    def handles(self) -> SceneHandles:
        """The scene's handles (RuntimeError before the first :meth:`draw`)."""
        if self._handles is None:
            raise RuntimeError("ConsoleScene.handles used before the first draw()")
        return self._handles

    @property
    def view(self) -> ConsoleView | None:
        """The view drawn last (None before the first :meth:`draw`)."""
        return self._view

    @property
    def heat_map_colors(self) -> Colors | None:
        """(N, 3) uint8 colour of each query point in the heat map shown (None before the first draw)."""
        return self._heat_colors

    @property
    def layer(self) -> str | None:
        """Name of the heat-map layer shown."""
        return self._layer

    def on_pick(self, callback: PickCallback) -> None:
        """Register ``callback(client_id, query_index)`` for clicks on the tissue or the resection surface."""
        self._pick_callbacks.append(callback)

    def draw(self, view: ConsoleView, *, layer: str | None = None) -> None:
        """Show ``view``; creates the scene on the first call, updates it in place afterwards.

        Args:
            view: the step to show.
            layer: heat-map layer to colour by; default: keep the current one if ``view`` has it, else the
                posterior mean, else the first layer.
        """
        chosen = layer or self._layer
        if chosen not in view.layers:
            if layer is not None:
                raise ValueError(f"layer must be one of {sorted(view.layers)}, got {layer!r}")
            chosen = POSTERIOR_MEAN if POSTERIOR_MEAN in view.layers else next(iter(view.layers))
        first = self._handles is None
        with self._server.atomic():
            if first:
                self._handles = self._create(view)
            self._view, self._layer = view, chosen
            self._update(view)
        if first:
            self._frame_camera(view)

    def animate(self, tissue_vertices: Floats, *, arm_links: tuple[ArmLinkMesh, ...] | None = None) -> None:
        """Move the tissue surface (and the arm) without redrawing anything else: one solver frame.

        Args:
            tissue_vertices: (V, 3) metres, scene frame, same V and faces as the view shown.
            arm_links: the arm's links at this frame (None: leave the arm as it is).
        """
        if self._view is None:
            raise RuntimeError("ConsoleScene.animate used before the first draw()")
        if np.shape(tissue_vertices) != self._view.tissue_vertices.shape:
            raise ValueError(f"tissue_vertices must have shape {self._view.tissue_vertices.shape}, "
                             f"got {np.shape(tissue_vertices)}")
        moved = dataclasses.replace(self._view, tissue_vertices=np.asarray(tissue_vertices),
                                    arm_links=self._view.arm_links if arm_links is None else arm_links)
        with self._server.atomic():
            self.handles.tissue.vertices = moved.tissue_vertices.astype(np.float32)
            if arm_links is not None:
                self._place_arm(arm_links)
        self._view = moved

    def set_layer(self, name: str) -> None:
        """Recolour the heat map by layer ``name`` of the current view."""
        if self._view is None or name not in self._view.layers:
            known = [] if self._view is None else sorted(self._view.layers)
            raise ValueError(f"name must be one of {known}, got {name!r}")
        self._paint_heat_map(self._view, name)
        self._layer = name

    def set_cloud_visible(self, visible: bool) -> None:
        """Show or hide the observed point cloud."""
        self._show_cloud = visible
        if self._view is not None:
            self.handles.cloud.visible = visible and self._view.cloud_points is not None

    @property
    def cloud_visible(self) -> bool:
        """Whether the observed cloud is shown (when the step has one)."""
        return self._show_cloud

    @property
    def tissue_style(self) -> str:
        """How the tissue is drawn (one of :data:`TISSUE_STYLES`)."""
        return self._tissue_style

    def set_tissue_style(self, style: str) -> None:
        """Draw the tissue as a wireframe, a translucent shell, or not at all."""
        if style not in TISSUE_STYLES:
            raise ValueError(f"style must be one of {TISSUE_STYLES}, got {style!r}")
        self._tissue_style = style
        if self._handles is not None:
            self._handles.tissue.visible = style == "translucent"
            self._handles.tissue_wireframe.visible = style == "wireframe"

    def framing(self, preset: str) -> tuple[Floats, Floats]:
        """(eye, look-at target) of camera ``preset``: "operator" (above the tissue, across from the arm's
        base) or "top" (straight down); "camera" is :meth:`camera_viewpoint`."""
        if self._view is None:
            raise RuntimeError("ConsoleScene.framing used before the first draw()")
        if preset not in FRAMED_PRESETS:
            raise ValueError(f"preset must be one of {FRAMED_PRESETS}, got {preset!r}")
        view = self._view
        lo, hi = self._footprint(view)
        base = _arm_base_xy(view)
        eye, target = geometry.framing(lo, hi, float(view.query_points[:, 2].mean()), base, top=preset == "top")
        # The control panel floats over the right of the 3D view: frame the tissue in the part left of it.
        forward = target - eye
        right = np.cross(forward, [0.0, 0.0, 1.0])
        shift = PANEL_SHIFT * float(np.max(hi - lo)) * right / max(float(np.linalg.norm(right)), 1e-12)
        return eye + shift, target + shift

    def camera_viewpoint(self) -> geometry.Viewpoint | None:
        """The depth camera's own viewpoint (pose and vertical field of view, orbiting the query grid's
        centre): the 3D view then shows what the camera panel shows. None when the view has no camera."""
        if self._view is None:
            raise RuntimeError("ConsoleScene.camera_viewpoint used before the first draw()")
        camera = self._view.camera
        if camera is None:
            return None
        return geometry.camera_viewpoint(camera.camera_to_scene, camera.intrinsics.fy, camera.intrinsics.height,
                                         self._view.query_points.mean(axis=0))

    def hide_arm_links(self, names: tuple[str, ...]) -> None:
        """Hide arm links ``names`` this scene does not draw (a client's scene: the live arm's links,
        which would otherwise show through on a stored step)."""
        h = self.handles
        for name in names:
            if name not in h.arm_links:
                h.arm_links[name] = self._scene.add_mesh_simple(f"/arm/{name}", _DEGENERATE_VERTS, _DEGENERATE_FACES,
                                                                visible=False)
            h.arm_links[name].visible = False

    def remove(self) -> None:
        """Remove every node this scene drew (a client's shadowing nodes: the live scene shows again)."""
        if self._handles is None:
            return
        for handle in self._handles.all():
            handle.remove()
        self._handles = None
        self._view = None
        self._arm_meshes.clear()

    def _create(self, view: ConsoleView) -> SceneHandles:
        s = self._scene
        spacing = geometry.grid_spacing(view.query_points)
        lo, hi = self._footprint(view)
        margin = 0.03
        z0 = float(view.query_points[:, 2].mean())
        surf = np.array([[lo[0] - margin, lo[1] - margin, z0], [hi[0] + margin, lo[1] - margin, z0],
                         [hi[0] + margin, hi[1] + margin, z0], [lo[0] - margin, hi[1] + margin, z0]])
        surface = s.add_mesh_simple("/surface", (surf - [0, 0, 0.0008]).astype(np.float32),
                                    np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32), color=SURFACE_COLOR,
                                    side="double", cast_shadow=False, receive_shadow=False)
        tissue = s.add_mesh_simple("/tissue", view.tissue_vertices.astype(np.float32),
                                   view.tissue_faces.astype(np.int32), color=TISSUE_COLOR,
                                   opacity=self._options.tissue_opacity, side="double",
                                   visible=self._tissue_style == "translucent", cast_shadow=False, receive_shadow=False)
        wireframe = s.add_mesh_simple("/tissue_wireframe", view.tissue_vertices.astype(np.float32),
                                      view.tissue_faces.astype(np.int32), color=TISSUE_COLOR, wireframe=True,
                                      opacity=0.55, visible=self._tissue_style == "wireframe", cast_shadow=False, receive_shadow=False)
        cloud = s.add_point_cloud("/cloud", _EMPTY_POINT, CLOUD_GREY, point_size=self._options.cloud_point_size,
                                  point_shape="circle", precision="float32")
        heat_map = s.add_image("/heat_map", np.zeros((2, 2, 4), dtype=np.uint8), 1.0, 1.0, format="png", cast_shadow=False, receive_shadow=False)
        lifted = s.add_mesh_simple("/lifted_region", _DEGENERATE_VERTS, _DEGENERATE_FACES, color=LIFT_BLUE,
                                   opacity=0.22, side="double", cast_shadow=False, receive_shadow=False)
        outline = s.add_line_segments("/lifted_outline", _EMPTY_SEGMENT, LIFT_BLUE, thickness=3.0,
                                      thickness_units="screen")
        hinge = s.add_mesh_simple("/hinge", _DEGENERATE_VERTS, _DEGENERATE_FACES, color=LIFT_BLUE, opacity=0.45,
                                  side="double", material="toon3", cast_shadow=False, receive_shadow=False)
        ghost = s.add_mesh_simple("/goal_ghost", _DEGENERATE_VERTS, _DEGENERATE_FACES, color=LIFT_BLUE, opacity=0.16,
                                  side="double", visible=False, cast_shadow=False, receive_shadow=False)
        star_radius = max(1.6 * spacing, 0.006)
        sv, sf = geometry.star_mesh(star_radius, thickness=0.0025)
        star = s.add_mesh_simple("/acquisition_star", sv.astype(np.float32), sf, color=GOLD, flat_shading=True, cast_shadow=False, receive_shadow=False)
        # A dark, larger star just under the gold one: an outline that keeps q* visible over magenta and yellow.
        hv, hf = geometry.star_mesh(1.45 * star_radius, thickness=0.0015, inner_ratio=0.5)
        halo = s.add_mesh_simple("/acquisition_halo", hv.astype(np.float32), hf, color=HALO_DARK, flat_shading=True,
                                 cast_shadow=False, receive_shadow=False)
        stem = s.add_line_segments("/acquisition_stem", _EMPTY_SEGMENT, GOLD, thickness=3.0, thickness_units="screen")
        star_label = s.add_label("/acquisition_label", "q*", font_screen_scale=0.9, anchor="center-left",
                                 visible=False)
        leader = s.add_line_segments("/acquisition_leader", _EMPTY_SEGMENT, HALO_DARK, thickness=2.0,
                                     thickness_units="screen")
        grasp = s.add_icosphere("/grasp_point", radius=max(0.6 * spacing, 0.0022), color=GRASP_GREEN, cast_shadow=False, receive_shadow=False)
        grasp_label = s.add_label("/grasp_label", "grasp", font_screen_scale=0.8, anchor="top-left", visible=False)
        arc = s.add_line_segments("/pull_arc", _EMPTY_SEGMENT, GRASP_GREEN, thickness=3.0, thickness_units="screen")
        arrow = s.add_arrows("/pull_arrow", np.zeros((1, 2, 3), dtype=np.float32), GRASP_GREEN,
                             shaft_radius=0.0006, head_radius=0.0022, head_length=0.005)
        candidates = s.add_point_cloud("/incision_candidates", _EMPTY_POINT, CANDIDATE_MAGENTA,
                                       point_size=0.4 * spacing, point_shape="circle", precision="float32",
                                       point_shading="flat")
        cuts = s.add_line_segments("/cut_discs", _EMPTY_SEGMENT, CUT_RED, thickness=3.0, thickness_units="screen")
        camera = s.add_camera_frustum("/camera", fov=1.0, aspect=4 / 3, scale=0.02, thickness=2.0,
                                      thickness_units="screen", color=(30, 30, 30), visible=False)
        if self._clickable:
            for clickable in (surface, tissue, wireframe):
                clickable.on_click(self._handle_click)
        return SceneHandles(surface, tissue, wireframe, cloud, heat_map, lifted, outline, hinge, ghost, star, halo,
                            stem, star_label, leader, grasp, grasp_label, arc, arrow, candidates, cuts, camera, {})

    def _update(self, view: ConsoleView) -> None:
        h = self.handles
        z0 = float(view.query_points[:, 2].mean())
        for mesh in (h.tissue, h.tissue_wireframe):
            mesh.vertices = view.tissue_vertices.astype(np.float32)
            mesh.faces = view.tissue_faces.astype(np.int32)

        if view.cloud_points is not None and len(view.cloud_points):
            h.cloud.points = view.cloud_points.astype(np.float32)
            h.cloud.colors = np.tile(np.array(CLOUD_GREY, dtype=np.uint8), (len(view.cloud_points), 1))
            h.cloud.visible = self._show_cloud
        else:
            h.cloud.visible = False

        self._paint_heat_map(view, self._layer or "")
        self._draw_retraction(view, z0)

        star_nodes = (h.star, h.star_halo, h.star_stem, h.star_label, h.star_leader)
        if view.acquisition_index is not None:
            self._place_star(view, view.acquisition_index)
        for node in star_nodes:
            node.visible = view.acquisition_index is not None

        if len(view.incision_candidates):
            # On top of everything at S: a little above the surface, larger than a grid cell's dot.
            h.incision_candidates.points = (view.query_points[view.incision_candidates]
                                            + [0, 0, 0.002]).astype(np.float32)
            h.incision_candidates.colors = np.tile(np.array(CANDIDATE_MAGENTA, dtype=np.uint8),
                                                   (len(view.incision_candidates), 1))
            h.incision_candidates.visible = True
        else:
            h.incision_candidates.visible = False

        if len(view.cut_disc_radii):
            centres = np.asarray(view.cut_disc_centres, dtype=np.float64).copy()
            centres[:, 2] = z0 + 0.002
            h.cut_discs.points = geometry.ring_segments(centres, view.cut_disc_radii).astype(np.float32)
            h.cut_discs.colors = np.array(CUT_RED, dtype=np.uint8)
            h.cut_discs.visible = True
        else:
            h.cut_discs.visible = False

        if view.camera is not None:
            k = view.camera.intrinsics
            t = view.camera.camera_to_scene
            h.camera.fov = geometry.vertical_fov(k.fy, k.height)
            h.camera.aspect = k.width / k.height
            h.camera.wxyz = vtf.SO3.from_matrix(t[:3, :3]).wxyz
            h.camera.position = t[:3, 3]
            h.camera.visible = True
        else:
            h.camera.visible = False

        self._place_arm(view.arm_links)

    def _place_star(self, view: ConsoleView, index: int) -> None:
        """q*: the gold star on its stem above the tissue there, its dark halo just under it, and its label
        off to the side with the fewest incision candidates (a leader line back to the star)."""
        h = self.handles
        q = view.query_points[index]
        top = geometry.ray_mesh_hit(np.array([q[0], q[1], 1e3]), np.array([0.0, 0.0, -1.0]),
                                    view.tissue_vertices, view.tissue_faces)
        z_star = float(q[2] if top is None else top[2]) + 0.008
        star = np.array([q[0], q[1], z_star])
        h.star.position = tuple(star)
        h.star_halo.position = (float(q[0]), float(q[1]), z_star - 0.0012)
        h.star_stem.points = np.array([[q, star]], dtype=np.float32)
        spacing = geometry.grid_spacing(view.query_points)
        inward = view.query_points[:, :2].mean(axis=0) - q[:2]
        inward = inward / max(float(np.linalg.norm(inward)), 1e-9)
        away = geometry.clear_direction(q[:2], view.query_points[view.incision_candidates, :2], 8 * spacing,
                                        prefer=inward + [0.0, 1.0])  # into the view, and towards its far side
        label = star + np.array([*(away * 4.0 * spacing), 0.004])
        h.star_label.text = f"q* target ({q[0] * 1000:.0f}, {q[1] * 1000:.0f}) mm"
        h.star_label.anchor = "center-left" if away[0] >= -1e-9 else "center-right"
        h.star_label.position = tuple(label)
        h.star_leader.points = np.array([[star, label]], dtype=np.float32)

    def _draw_retraction(self, view: ConsoleView, z0: float) -> None:
        """The proposed (or executing) retraction: the lifted region bounded by the tissue's footprint,
        the hinge as a low wall, the grasp point and its pull arc up and over the hinge."""
        h = self.handles
        plane = view.retraction_plane
        if plane is None:
            for node in (h.lifted_region, h.lifted_outline, h.hinge, h.goal_ghost, h.grasp, h.grasp_label,
                         h.pull_arc, h.pull_arrow):
                node.visible = False
            return
        if view.pending_gate == "retraction":  # the goal shape (the fold's end) as a faint ghost
            h.goal_ghost.vertices = goal_shape(view.tissue_vertices, RetractionPlane(plane[:2], plane[2])).astype(
                np.float32)
            h.goal_ghost.faces = view.tissue_faces.astype(np.int32)
        h.goal_ghost.visible = view.pending_gate == "retraction"
        xy = view.tissue_vertices[:, :2]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        poly = geometry.half_plane_polygon(lo, hi, plane)
        if len(poly) >= 3:
            ring = np.column_stack([poly, np.full(len(poly), z0 + 0.001)]).astype(np.float32)
            h.lifted_region.vertices = ring
            h.lifted_region.faces = geometry.fan_triangles(len(poly)).astype(np.uint32)  # viser's face dtype
            h.lifted_outline.points = np.stack([ring, np.roll(ring, -1, axis=0)], axis=1)
        # The fill only while the retraction is proposed: afterwards it would hide the map it exposed.
        h.lifted_outline.visible = len(poly) >= 3
        h.lifted_region.visible = len(poly) >= 3 and view.pending_gate == "retraction"
        quad = geometry.hinge_quad(lo, hi, plane, 0.006, z0)
        if quad is not None:
            h.hinge.vertices = quad[0].astype(np.float32)
            h.hinge.faces = quad[1].astype(np.uint32)
        h.hinge.visible = quad is not None
        grasp = view.grasp_point
        if grasp is None:
            for node in (h.grasp, h.grasp_label, h.pull_arc, h.pull_arrow):
                node.visible = False
            return
        arc = geometry.pull_arc(grasp, plane, z0)
        h.grasp.position = np.asarray(grasp, dtype=np.float64)
        h.grasp_label.text = f"grasp ({grasp[0] * 1000:.0f}, {grasp[1] * 1000:.0f}) mm"
        h.grasp_label.position = (float(grasp[0]), float(grasp[1]), float(grasp[2]) - 0.002)
        h.pull_arc.points = np.stack([arc[:-2], arc[1:-1]], axis=1).astype(np.float32)
        h.pull_arrow.points = np.array([[arc[-2], arc[-1]]], dtype=np.float32)
        for node in (h.grasp, h.grasp_label, h.pull_arc, h.pull_arrow):
            node.visible = True

    def _place_arm(self, links: tuple[ArmLinkMesh, ...]) -> None:
        """Pose the arm's links; a link's mesh is only re-sent when a different array is given."""
        h = self.handles
        shown = set()
        for link in links:
            node = h.arm_links.get(link.name)
            if node is None:
                node = self._scene.add_mesh_simple(
                    f"/arm/{link.name}", link.vertices.astype(np.float32), link.faces.astype(np.int32),
                    color=ARM_COLOR, cast_shadow=False, receive_shadow=False)
                h.arm_links[link.name] = node
            elif self._arm_meshes.get(link.name) != (id(link.vertices), id(link.faces)):
                node.vertices = link.vertices.astype(np.float32)
                node.faces = link.faces.astype(np.int32)
            self._arm_meshes[link.name] = (id(link.vertices), id(link.faces))
            node.wxyz = vtf.SO3.from_matrix(link.link_to_scene[:3, :3]).wxyz
            node.position = link.link_to_scene[:3, 3]
            node.visible = True
            shown.add(link.name)
        for name, node in h.arm_links.items():
            if name not in shown:
                node.visible = False

    def _paint_heat_map(self, view: ConsoleView, layer: str) -> None:
        """Colour the query grid by ``layer``, as an unlit RGBA image lying just above S."""
        h = self.handles
        if self._raster is None or not np.array_equal(self._raster[3], view.query_points):
            index, lo, hi = geometry.grid_raster(view.query_points)
            self._raster = (index, lo, hi, view.query_points.copy())
            h.heat_map.render_width, h.heat_map.render_height = float(hi[0] - lo[0]), float(hi[1] - lo[1])
            z = float(view.query_points[:, 2].mean()) + 0.0005
            h.heat_map.position = (float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2, z)
        index = self._raster[0]
        colors = colorize(layer_style(layer), view.layers[layer])
        rgba = np.zeros((*index.shape, 4), dtype=np.uint8)
        inside = index >= 0
        rgba[inside, :3] = colors[index[inside]]
        rgba[inside, 3] = 255
        h.heat_map.image = rgba
        self._heat_colors = colors

    @staticmethod
    def _footprint(view: ConsoleView) -> tuple[Floats, Floats]:
        """xy bounding box (lo (2,), hi (2,)) of the query grid and the tissue, metres."""
        xy = np.vstack([view.query_points[:, :2], view.tissue_vertices[:, :2]])
        return xy.min(axis=0), xy.max(axis=0)

    def _frame_camera(self, view: ConsoleView) -> None:
        """The default view: the "operator" preset (above the tissue, across from the arm's base)."""
        if self._scene is not self._server.scene:
            return  # a client's stored step keeps that client's camera
        eye, target = self.framing("operator")
        cam = self._server.initial_camera
        cam.look_at = tuple(target)
        cam.position = tuple(eye)
        cam.up = (0.0, 0.0, 1.0)
        for client in self._server.get_clients().values():
            client.camera.look_at = target
            client.camera.position = eye

    def _handle_click(self, event: viser.SceneNodePointerEvent) -> None:
        view = self._view
        if view is None:
            return
        index = geometry.pick_query_point(np.array(event.ray_origin), np.array(event.ray_direction),
                                          view.query_points, view.tissue_vertices, view.tissue_faces)
        if index is None:
            return
        for callback in self._pick_callbacks:
            callback(event.client_id, index)


def _arm_base_xy(view: ConsoleView) -> Floats | None:
    """(2,) xy of the arm link farthest from the tissue (its base), or None without an arm."""
    if not view.arm_links:
        return None
    centre = view.query_points[:, :2].mean(axis=0)
    xy = np.array([link.link_to_scene[:2, 3] for link in view.arm_links])
    return xy[int(np.argmax(np.linalg.norm(xy - centre, axis=1)))]
