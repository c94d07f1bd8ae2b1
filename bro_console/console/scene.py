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
from bro_console.console.layers import colorize, layer_style
from bro_console.console.view_state import POSTERIOR_MEAN, ArmLinkMesh, ConsoleView

GOLD = (255, 196, 0)
INCISION_PINK = (255, 64, 170)
TISSUE_COLOR = (214, 150, 128)
SURFACE_COLOR = (196, 200, 206)
PLANE_COLOR = (70, 140, 255)
LIFTED_COLOR = (150, 200, 255)
CUT_COLOR = (120, 0, 20)
CLOUD_COLOR = (90, 90, 90)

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
    """

    tissue_opacity: float = 0.45
    cloud_point_size: float = 0.0015
    environment_map: str | None = None
    show_cloud: bool = True


@dataclass
class SceneHandles:
    """The viser handles of every element the scene draws."""

    surface: viser.MeshHandle
    tissue: viser.MeshHandle
    cloud: viser.PointCloudHandle
    heat_map: viser.ImageHandle
    lifted_region: viser.MeshHandle
    lifted_outline: viser.LineSegmentsHandle
    retraction_plane: viser.MeshHandle
    star: viser.MeshHandle
    star_stem: viser.LineSegmentsHandle
    incision_candidates: viser.PointCloudHandle
    cut_discs: viser.LineSegmentsHandle
    camera: viser.CameraFrustumHandle
    arm_links: dict[str, viser.MeshHandle]


_EMPTY_POINT = np.zeros((1, 3), dtype=np.float32)
_EMPTY_SEGMENT = np.zeros((1, 2, 3), dtype=np.float32)
_DEGENERATE_VERTS = np.zeros((3, 3), dtype=np.float32)
_DEGENERATE_FACES = np.array([[0, 1, 2]], dtype=np.int32)


class ConsoleScene:
    """The console's 3D view: tissue, resection surface, observed cloud, heat map, q*, plane, candidates.

    Args:
        server: the viser server to draw into (server scope: all browsers see it).
        options: appearance.
    """

    def __init__(self, server: viser.ViserServer, *, options: SceneOptions | None = None) -> None:
        self._server = server
        self._options = options or SceneOptions()
        self._show_cloud = self._options.show_cloud
        self._view: ConsoleView | None = None
        self._layer: str | None = None
        self._handles: SceneHandles | None = None
        self._pick_callbacks: list[PickCallback] = []
        self._raster: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._heat_colors: np.ndarray | None = None
        self._arm_meshes: dict[str, tuple[int, int]] = {}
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
    def heat_map_colors(self) -> np.ndarray | None:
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

    def animate(self, tissue_vertices: np.ndarray, *, arm_links: tuple[ArmLinkMesh, ...] | None = None) -> None:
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

    def _create(self, view: ConsoleView) -> SceneHandles:
        s = self._server.scene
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
                                   opacity=self._options.tissue_opacity, side="double", cast_shadow=False,
                                   receive_shadow=False)
        cloud = s.add_point_cloud("/cloud", _EMPTY_POINT, CLOUD_COLOR, point_size=self._options.cloud_point_size,
                                  point_shape="circle", precision="float32")
        heat_map = s.add_image("/heat_map", np.zeros((2, 2, 4), dtype=np.uint8), 1.0, 1.0, format="png",
                               cast_shadow=False, receive_shadow=False)
        lifted = s.add_mesh_simple("/lifted_region", _DEGENERATE_VERTS, _DEGENERATE_FACES, color=LIFTED_COLOR,
                                   opacity=0.35, side="double", cast_shadow=False, receive_shadow=False)
        outline = s.add_line_segments("/lifted_outline", _EMPTY_SEGMENT, PLANE_COLOR, thickness=3.0,
                                      thickness_units="screen")
        plane = s.add_mesh_simple("/retraction_plane", _DEGENERATE_VERTS, _DEGENERATE_FACES, color=PLANE_COLOR,
                                  opacity=0.3, side="double", material="toon3", cast_shadow=False,
                                  receive_shadow=False)
        sv, sf = geometry.star_mesh(max(1.6 * spacing, 0.006), thickness=0.0025)
        star = s.add_mesh_simple("/acquisition_star", sv.astype(np.float32), sf, color=GOLD, flat_shading=True,
                                 cast_shadow=False, receive_shadow=False)
        stem = s.add_line_segments("/acquisition_stem", _EMPTY_SEGMENT, GOLD, thickness=3.0,
                                   thickness_units="screen")
        candidates = s.add_point_cloud("/incision_candidates", _EMPTY_POINT, INCISION_PINK,
                                       point_size=0.4 * spacing, point_shape="circle", precision="float32",
                                       point_shading="flat")
        cuts = s.add_line_segments("/cut_discs", _EMPTY_SEGMENT, CUT_COLOR, thickness=3.0,
                                   thickness_units="screen")
        camera = s.add_camera_frustum("/camera", fov=1.0, aspect=4 / 3, scale=0.02, thickness=2.0,
                                      thickness_units="screen", color=(30, 30, 30), visible=False)
        for clickable in (surface, tissue):
            clickable.on_click(self._handle_click)
        return SceneHandles(surface, tissue, cloud, heat_map, lifted, outline, plane, star, stem, candidates, cuts,
                            camera, {})

    def _update(self, view: ConsoleView) -> None:
        h = self.handles
        z0 = float(view.query_points[:, 2].mean())
        h.tissue.vertices = view.tissue_vertices.astype(np.float32)
        h.tissue.faces = view.tissue_faces.astype(np.int32)

        if view.cloud_points is not None and len(view.cloud_points):
            h.cloud.points = view.cloud_points.astype(np.float32)
            h.cloud.colors = (np.asarray(view.cloud_colors, dtype=np.uint8) if view.cloud_colors is not None
                              else np.tile(np.array(CLOUD_COLOR, dtype=np.uint8), (len(view.cloud_points), 1)))
            h.cloud.visible = self._show_cloud
        else:
            h.cloud.visible = False

        self._paint_heat_map(view, self._layer or "")

        lo, hi = self._footprint(view)
        pad = 0.5 * geometry.grid_spacing(view.query_points)
        if view.retraction_plane is not None:
            poly = geometry.half_plane_polygon(lo - pad, hi + pad, view.retraction_plane)
            if len(poly) >= 3:
                ring = np.column_stack([poly, np.full(len(poly), z0 + 0.001)]).astype(np.float32)
                h.lifted_region.vertices = ring
                h.lifted_region.faces = geometry.fan_triangles(len(poly))
                h.lifted_outline.points = np.stack([ring, np.roll(ring, -1, axis=0)], axis=1)
            h.lifted_region.visible = h.lifted_outline.visible = len(poly) >= 3
            height = max(0.03, float(np.ptp(view.tissue_vertices[:, 2])) * 1.5)
            quad = geometry.hinge_quad(lo - pad, hi + pad, view.retraction_plane, height, z0)
            if quad is not None:
                h.retraction_plane.vertices = quad[0].astype(np.float32)
                h.retraction_plane.faces = quad[1]
            h.retraction_plane.visible = quad is not None
        else:
            h.lifted_region.visible = h.lifted_outline.visible = False
            h.retraction_plane.visible = False

        if view.acquisition_index is not None:
            q = view.query_points[view.acquisition_index]
            top = geometry.ray_mesh_hit(np.array([q[0], q[1], 1e3]), np.array([0.0, 0.0, -1.0]),
                                        view.tissue_vertices, view.tissue_faces)
            z_star = (q[2] if top is None else top[2]) + 0.008
            h.star.position = (float(q[0]), float(q[1]), float(z_star))
            h.star_stem.points = np.array([[[q[0], q[1], q[2]], [q[0], q[1], z_star]]], dtype=np.float32)
            h.star.visible = h.star_stem.visible = True
        else:
            h.star.visible = h.star_stem.visible = False

        if len(view.incision_candidates):
            h.incision_candidates.points = (view.query_points[view.incision_candidates]
                                            + [0, 0, 0.0015]).astype(np.float32)
            h.incision_candidates.colors = np.tile(np.array(INCISION_PINK, dtype=np.uint8),
                                                   (len(view.incision_candidates), 1))
            h.incision_candidates.visible = True
        else:
            h.incision_candidates.visible = False

        if len(view.cut_disc_radii):
            centres = np.asarray(view.cut_disc_centres, dtype=np.float64).copy()
            centres[:, 2] = z0 + 0.002
            h.cut_discs.points = geometry.ring_segments(centres, view.cut_disc_radii).astype(np.float32)
            h.cut_discs.colors = np.array(CUT_COLOR, dtype=np.uint8)
            h.cut_discs.visible = True
        else:
            h.cut_discs.visible = False

        if view.camera is not None:
            k = view.camera.intrinsics
            t = view.camera.camera_to_scene
            h.camera.fov = float(2 * np.arctan2(k.height / 2, k.fy))
            h.camera.aspect = k.width / k.height
            h.camera.wxyz = vtf.SO3.from_matrix(t[:3, :3]).wxyz
            h.camera.position = t[:3, 3]
            h.camera.visible = True
        else:
            h.camera.visible = False

        self._place_arm(view.arm_links)

    def _place_arm(self, links: tuple[ArmLinkMesh, ...]) -> None:
        """Pose the arm's links; a link's mesh is only re-sent when a different array is given."""
        h = self.handles
        shown = set()
        for link in links:
            node = h.arm_links.get(link.name)
            if node is None:
                node = self._server.scene.add_mesh_simple(
                    f"/arm/{link.name}", link.vertices.astype(np.float32), link.faces.astype(np.int32),
                    color=(170, 175, 185), cast_shadow=False, receive_shadow=False)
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
    def _footprint(view: ConsoleView) -> tuple[np.ndarray, np.ndarray]:
        """xy bounding box (lo (2,), hi (2,)) of the query grid and the tissue, metres."""
        xy = np.vstack([view.query_points[:, :2], view.tissue_vertices[:, :2]])
        return xy.min(axis=0), xy.max(axis=0)

    def _frame_camera(self, view: ConsoleView) -> None:
        """Look at the tissue from the front (-y) and above, far enough to see the whole footprint.

        The look-at point sits right of the footprint's centre, so the tissue appears left of the middle of the
        canvas, clear of the control panel that floats over its right side.
        """
        lo, hi = self._footprint(view)
        extent = float(np.max(hi - lo))
        centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, float(view.query_points[:, 2].mean())])
        target = centre + np.array([0.22 * extent, 0.0, 0.0])
        eye = target + np.array([0.0, -0.75 * extent, 0.9 * extent])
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
