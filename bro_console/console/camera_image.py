"""The camera panel's picture: the latest RGB frame with the plan drawn over it in the camera's own projection
(q*, the incision candidates, the grasp point, the hinge line and the outline of the region that lifts),
beside the depth image colour-mapped.

Pure numpy (and a matplotlib colour map): a scene point p projects to pixel (u, v) through the camera's
pose T (camera -> scene, OpenCV axes) and intrinsics K: x_c = T^-1 p, (u, v) = (f_x x/z + c_x, f_y y/z + c_y).

The picture is the camera's, so it is turned as the camera stands (the black frustum in the 3D view): image
up is the camera's -y, not the scene's. The 3D view's "Camera view" preset looks from the same pose with
the same vertical field of view, so the two then agree.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.console import geometry
from bro_console.console.palette import (CANDIDATE_MAGENTA, GOLD, GRASP_GREEN, HALO_DARK, LIFT_BLUE, MISSED_ORANGE,
                                         RGB, TOOL_CYAN)
from bro_console.console.view_state import ConsoleView
from bro_console.loop.array_types import Depth, Floats, Image, Mask


def project(frame: RGBDFrame, points: Floats) -> tuple[Floats, Mask]:
    """Pixel coordinates of scene points in ``frame``'s image.

    Args:
        frame: the frame (its intrinsics and camera_to_scene).
        points: (n, 3) metres, scene frame.

    Returns:
        uv (n, 2) float64 pixel coordinates (u right, v down), and in_front (n,) bool: z_c > 0 and inside
        the image.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    scene_to_camera = np.linalg.inv(frame.camera_to_scene)
    k = frame.intrinsics
    uv = k.project(p @ scene_to_camera[:3, :3].T + scene_to_camera[:3, 3])
    inside = (np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < k.width)
              & (uv[:, 1] >= 0) & (uv[:, 1] < k.height))
    return uv, inside


def _disc(image: Image, centre: Floats, radius: float, color: RGB, *, ring: bool = False) -> None:
    h, w = image.shape[:2]
    r = int(np.ceil(radius)) + 1
    u0, v0 = int(round(centre[0])), int(round(centre[1]))
    vs, us = np.mgrid[max(0, v0 - r):min(h, v0 + r + 1), max(0, u0 - r):min(w, u0 + r + 1)]
    d = np.hypot(us - centre[0], vs - centre[1])
    mask = (d <= radius) & (d >= radius - 1.6) if ring else d <= radius
    image[vs[mask], us[mask]] = color


def depth_colormap(depth_m: Depth) -> Image:
    """(H, W, 3) uint8: depth through the 'turbo' colour map over its valid range; no return is black."""
    import matplotlib

    valid = depth_m > 0
    out = np.zeros((*depth_m.shape, 3), dtype=np.uint8)
    if not np.any(valid):
        return out
    lo, hi = float(depth_m[valid].min()), float(depth_m[valid].max())
    scaled = (depth_m - lo) / max(hi - lo, 1e-6)
    rgb = matplotlib.colormaps["turbo"](np.clip(scaled, 0.0, 1.0))[..., :3]
    out[valid] = (rgb[valid] * 255).round().astype(np.uint8)
    return out


def crop_box(frame: RGBDFrame, region: Floats, margin: float = 0.25,
             min_aspect: float = 4.0 / 3.0) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1) pixel box around the projection of scene points ``region`` (e.g. the query grid),
    grown by ``margin`` of its size on each side and widened (inside the image) to at least ``min_aspect``
    width : height, so the panel's picture is never taller than a 4:3 frame; the whole image when nothing
    projects into it."""
    k = frame.intrinsics
    uv, inside = project(frame, region)
    if not np.any(inside):
        return 0, 0, k.width, k.height
    lo, hi = uv[inside].min(axis=0), uv[inside].max(axis=0)
    pad = margin * (hi - lo) + 8
    u0, v0 = np.floor(np.maximum(lo - pad, 0)).astype(int)
    u1, v1 = np.ceil(np.minimum(hi + pad, [k.width, k.height])).astype(int)
    width = min(int(np.ceil(min_aspect * (v1 - v0))), k.width)
    if u1 - u0 < width:  # widen about the box's centre, shifted to stay inside the image
        u0 = int(np.clip(round((u0 + u1 - width) / 2), 0, k.width - width))
        u1 = u0 + width
    return int(u0), int(v0), int(u1), int(v1)


@dataclass(frozen=True, eq=False)
class PlanOverlay:
    """What the camera panel draws over the frame: the plan on screen, every point in the scene frame.

    Attributes:
        q_star: (3,) metres, or None: the target q* (a gold ring with a dark halo, on top of everything).
        candidates: (k, 3) metres: the incision candidates (magenta dots).
        grasp: (3,) metres, or None: where the arm will grasp (a green disc).
        hinge: (2, 3) metres, or None: the ends of the hinge line on the surface (a thick blue line).
        lifted_outline: (m, 3) metres: the outline of the region that lifts, a closed polygon (thin blue).
        missed_q_star: (3,) metres, or None: the q* the last retraction did not expose (an orange cross).
    """

    q_star: Floats | None = None
    candidates: Floats = field(default_factory=lambda: np.zeros((0, 3)))
    grasp: Floats | None = None
    hinge: Floats | None = None
    lifted_outline: Floats = field(default_factory=lambda: np.zeros((0, 3)))
    missed_q_star: Floats | None = None

    def key(self) -> bytes:
        """The overlay's content as bytes (equal overlays, equal keys): what decides a redraw."""
        parts = (self.q_star, self.candidates, self.grasp, self.hinge, self.lifted_outline, self.missed_q_star)
        return b"|".join(b"-" if p is None else np.asarray(p, dtype=np.float64).tobytes() for p in parts)


def plan_overlay(view: ConsoleView) -> PlanOverlay:
    """The plan ``view`` shows, as the camera panel draws it: the same q*, candidates, grasp, hinge line and
    lifted region (bounded by the tissue's footprint, on the surface) as the 3D view."""
    q = view.query_points
    z0 = float(q[:, 2].mean())
    hinge = outline = None
    if view.retraction_plane is not None:
        xy = view.tissue_vertices[:, :2]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        quad = geometry.hinge_quad(lo, hi, view.retraction_plane, 0.0, z0)
        hinge = None if quad is None else quad[0][:2]
        poly = geometry.half_plane_polygon(lo, hi, view.retraction_plane)
        outline = np.column_stack([poly, np.full(len(poly), z0)])
    return PlanOverlay(
        q_star=None if view.acquisition_index is None else q[view.acquisition_index],
        candidates=q[np.asarray(view.incision_candidates, dtype=np.int64)],
        grasp=None if view.grasp_point is None else np.asarray(view.grasp_point, dtype=np.float64),
        hinge=hinge, lifted_outline=np.zeros((0, 3)) if outline is None else outline,
        missed_q_star=None if view.missed_q_star is None else q[view.missed_q_star])


def camera_panel_images(frame: RGBDFrame, *, region: Floats | None = None, plan: PlanOverlay | None = None,
                        tool_tip_uv: tuple[float, float] | None = None,
                        min_width: int = 320) -> tuple[Image, Image]:
    """The camera panel's RGB image with ``plan`` drawn over it in the camera's own projection, and its depth
    image colour-mapped, both cropped to ``region``'s projection (the tissue) and upscaled (nearest) to at
    least ``min_width`` pixels wide.

    Args:
        frame: the RGB-D frame.
        region: (n, 3) metres, scene frame: what to frame (None: the whole image).
        plan: what to draw over the frame (None: nothing).
        tool_tip_uv: pixel of the tool tip as the registration predicts it (a cyan cross), or None.

    Returns:
        rgb (h, w, 3) uint8, depth (h, w, 3) uint8.
    """
    rgb = np.array(frame.color, dtype=np.uint8, copy=True)
    depth = depth_colormap(frame.depth_m)
    u0, v0, u1, v1 = (0, 0, rgb.shape[1], rgb.shape[0]) if region is None else crop_box(frame, region)
    zoom = max(1, int(np.ceil(min_width / max(u1 - u0, 1))))
    rgb = np.repeat(np.repeat(rgb[v0:v1, u0:u1], zoom, axis=0), zoom, axis=1)
    depth = np.repeat(np.repeat(depth[v0:v1, u0:u1], zoom, axis=0), zoom, axis=1)
    offset = np.array([u0, v0], dtype=np.float64)

    def shown(points: Floats) -> tuple[Floats, Mask]:
        """Pixels of ``points`` in the cropped, zoomed image, and which lie in front of the camera."""
        uv = project(frame, points)[0]
        return (uv - offset + 0.5) * zoom, np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1])

    if plan is not None:
        _draw_plan(rgb, plan, shown, zoom)
    if tool_tip_uv is not None:
        centre = (np.asarray(tool_tip_uv, dtype=np.float64) - offset + 0.5) * zoom
        _cross(rgb, centre, 5.0 * zoom + 3.0, TOOL_CYAN)
    return np.ascontiguousarray(rgb), np.ascontiguousarray(depth)


def _draw_plan(rgb: Image, plan: PlanOverlay, shown: Callable[[Floats], tuple[Floats, Mask]],
               zoom: int) -> None:
    """Draw ``plan`` into ``rgb``, the q* last so nothing hides it: outline, hinge, candidates, grasp, q*."""
    if len(plan.lifted_outline) >= 3:
        uv, ok = shown(plan.lifted_outline)
        for i in range(len(uv)):
            j = (i + 1) % len(uv)
            if ok[i] and ok[j]:
                _line(rgb, uv[i], uv[j], 0.6 * zoom + 0.6, LIFT_BLUE)
    if plan.hinge is not None:
        uv, ok = shown(plan.hinge)
        if ok.all():
            _line(rgb, uv[0], uv[1], 1.0 * zoom + 1.0, LIFT_BLUE)
    if len(plan.candidates):
        uv, ok = shown(plan.candidates)
        for centre in uv[ok]:
            _disc(rgb, centre, 1.2 * zoom + 1.0, CANDIDATE_MAGENTA)
    if plan.grasp is not None:
        uv, ok = shown(np.asarray(plan.grasp)[None])
        if ok[0]:
            _disc(rgb, uv[0], 2.0 * zoom + 2.0, HALO_DARK)
            _disc(rgb, uv[0], 1.6 * zoom + 1.4, GRASP_GREEN)
    if plan.missed_q_star is not None:
        uv, ok = shown(np.asarray(plan.missed_q_star)[None])
        if ok[0]:
            _diagonal_cross(rgb, uv[0], 4.0 * zoom + 3.0, MISSED_ORANGE)
    if plan.q_star is not None:
        uv, ok = shown(np.asarray(plan.q_star)[None])
        if ok[0]:
            radius = 4.0 * zoom + 3.0
            _disc(rgb, uv[0], radius + 1.5, HALO_DARK, ring=True)
            _disc(rgb, uv[0], radius, GOLD, ring=True)
            _disc(rgb, uv[0], radius - 1.6, HALO_DARK, ring=True)
            _disc(rgb, uv[0], 0.8 * zoom + 1.0, GOLD)


def _line(image: Image, p0: Floats, p1: Floats, half_width: float, color: RGB) -> None:
    """A straight line from pixel ``p0`` to ``p1`` (either may lie outside the image), ``2 half_width`` thick."""
    h, w = image.shape[:2]
    clipped = _clip_segment(p0, p1, np.array([-half_width - 1, -half_width - 1]),
                            np.array([w + half_width, h + half_width]))
    if clipped is None:
        return
    a, b = clipped
    t = np.linspace(0.0, 1.0, int(np.ceil(np.hypot(*(b - a)))) + 1)[:, None]
    points = a + t * (b - a)
    r = int(np.ceil(half_width))
    for du in range(-r, r + 1):
        for dv in range(-r, r + 1):
            if du * du + dv * dv > half_width * half_width + 0.25:
                continue
            u = np.round(points[:, 0] + du).astype(int)
            v = np.round(points[:, 1] + dv).astype(int)
            keep = (u >= 0) & (u < w) & (v >= 0) & (v < h)
            image[v[keep], u[keep]] = color


def _clip_segment(p0: Floats, p1: Floats, lo: Floats, hi: Floats) -> tuple[Floats, Floats] | None:
    """The part of segment ``p0``-``p1`` (pixels) inside the box [lo, hi] (Liang-Barsky), or None."""
    d = p1 - p0
    t0, t1 = 0.0, 1.0
    for k in range(2):
        if abs(d[k]) < 1e-12:
            if not lo[k] <= p0[k] <= hi[k]:
                return None
            continue
        a, b = (lo[k] - p0[k]) / d[k], (hi[k] - p0[k]) / d[k]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return None if t1 < t0 else (p0 + t0 * d, p0 + t1 * d)


def _diagonal_cross(image: Image, centre: Floats, half: float, color: RGB) -> None:
    """An X of half-width ``half`` pixels, two pixels thick."""
    h, w = image.shape[:2]
    steps = np.arange(-int(round(half)), int(round(half)) + 1)
    for du, dv in ((steps, steps), (steps, -steps), (steps + 1, steps), (steps + 1, -steps)):
        u, v = np.round(centre[0] + du).astype(int), np.round(centre[1] + dv).astype(int)
        keep = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        image[v[keep], u[keep]] = color


def _cross(image: Image, centre: Floats, half: float, color: RGB) -> None:
    h, w = image.shape[:2]
    u, v = int(round(centre[0])), int(round(centre[1]))
    r = int(round(half))
    if 0 <= v < h:
        image[v, max(0, u - r):min(w, u + r + 1)] = color
    if 0 <= u < w:
        image[max(0, v - r):min(h, v + r + 1), u] = color
