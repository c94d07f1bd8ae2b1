"""The camera panel's picture: the latest RGB frame with q* and the incision candidates projected onto it,
beside the depth image colour-mapped.

Pure numpy (and a matplotlib colour map): a scene point p projects to pixel (u, v) through the camera's
pose T (camera -> scene, OpenCV axes) and intrinsics K: x_c = T^-1 p, (u, v) = (f_x x/z + c_x, f_y y/z + c_y).
"""

from __future__ import annotations

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.console.palette import CANDIDATE_MAGENTA, GOLD, MISSED_ORANGE, RGB, TOOL_CYAN


def project(frame: RGBDFrame, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def _disc(image: np.ndarray, centre: np.ndarray, radius: float, color: RGB, *, ring: bool = False) -> None:
    h, w = image.shape[:2]
    r = int(np.ceil(radius)) + 1
    u0, v0 = int(round(centre[0])), int(round(centre[1]))
    vs, us = np.mgrid[max(0, v0 - r):min(h, v0 + r + 1), max(0, u0 - r):min(w, u0 + r + 1)]
    d = np.hypot(us - centre[0], vs - centre[1])
    mask = (d <= radius) & (d >= radius - 1.6) if ring else d <= radius
    image[vs[mask], us[mask]] = color


def depth_colormap(depth_m: np.ndarray) -> np.ndarray:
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


def crop_box(frame: RGBDFrame, region: np.ndarray, margin: float = 0.25) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1) pixel box around the projection of scene points ``region`` (e.g. the query grid),
    grown by ``margin`` of its size on each side; the whole image when nothing projects into it."""
    k = frame.intrinsics
    uv, inside = project(frame, region)
    if not np.any(inside):
        return 0, 0, k.width, k.height
    lo, hi = uv[inside].min(axis=0), uv[inside].max(axis=0)
    pad = margin * (hi - lo) + 8
    u0, v0 = np.floor(np.maximum(lo - pad, 0)).astype(int)
    u1, v1 = np.ceil(np.minimum(hi + pad, [k.width, k.height])).astype(int)
    return int(u0), int(v0), int(u1), int(v1)


def camera_panel_images(frame: RGBDFrame, *, region: np.ndarray | None = None, q_star: np.ndarray | None = None,
                        candidates: np.ndarray | None = None, tool_tip_uv: tuple[float, float] | None = None,
                        missed_q_star: np.ndarray | None = None, min_width: int = 320) -> tuple[np.ndarray, np.ndarray]:
    """The camera panel's RGB image (q* as a gold ring, the candidates as magenta dots) and its depth image
    colour-mapped, both cropped to ``region``'s projection (the tissue) and upscaled (nearest) to at
    least ``min_width`` pixels wide.

    Args:
        frame: the RGB-D frame.
        region: (n, 3) metres, scene frame: what to frame (None: the whole image).
        q_star: (3,) metres, scene frame, or None.
        candidates: (k, 3) metres, scene frame, or None.
        tool_tip_uv: pixel of the tool tip as the registration predicts it (a cyan cross), or None.
        missed_q_star: (3,) metres, scene frame: the q* the last retraction did not expose (an orange
            diagonal cross), or None.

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
    if candidates is not None and len(candidates):
        uv, inside = project(frame, candidates)
        for centre in uv[inside]:
            _disc(rgb, (centre - offset + 0.5) * zoom, 1.2 * zoom + 1.0, CANDIDATE_MAGENTA)
    if q_star is not None:
        uv, inside = project(frame, np.asarray(q_star)[None])
        if inside[0]:
            centre = (uv[0] - offset + 0.5) * zoom
            _disc(rgb, centre, 4.0 * zoom + 3.0, GOLD, ring=True)
            _disc(rgb, centre, 0.8 * zoom + 1.0, GOLD)
    if missed_q_star is not None:
        uv, inside = project(frame, np.asarray(missed_q_star)[None])
        if inside[0]:
            _diagonal_cross(rgb, (uv[0] - offset + 0.5) * zoom, 4.0 * zoom + 3.0, MISSED_ORANGE)
    if tool_tip_uv is not None:
        centre = (np.asarray(tool_tip_uv, dtype=np.float64) - offset + 0.5) * zoom
        _cross(rgb, centre, 5.0 * zoom + 3.0, TOOL_CYAN)
    return np.ascontiguousarray(rgb), np.ascontiguousarray(depth)


def _diagonal_cross(image: np.ndarray, centre: np.ndarray, half: float, color: RGB) -> None:
    """An X of half-width ``half`` pixels, two pixels thick."""
    h, w = image.shape[:2]
    steps = np.arange(-int(round(half)), int(round(half)) + 1)
    for du, dv in ((steps, steps), (steps, -steps), (steps + 1, steps), (steps + 1, -steps)):
        u, v = np.round(centre[0] + du).astype(int), np.round(centre[1] + dv).astype(int)
        keep = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        image[v[keep], u[keep]] = color


def _cross(image: np.ndarray, centre: np.ndarray, half: float, color: RGB) -> None:
    h, w = image.shape[:2]
    u, v = int(round(centre[0])), int(round(centre[1]))
    r = int(round(half))
    if 0 <= v < h:
        image[v, max(0, u - r):min(w, u + r + 1)] = color
    if 0 <= u < w:
        image[max(0, v - r):min(h, v + r + 1), u] = color
