"""Small geometric helpers of the console: the q* star, ray picking, the lifted-region polygon, disc rings,
camera framings (the presets, and the depth camera's own viewpoint).

Pure numpy; all positions in the scene frame (metres), S is the plane z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from bro_console.loop.array_types import Faces32, Floats, Indices


def star_mesh(outer_radius: float, *, inner_ratio: float = 0.45, thickness: float = 0.002,
              n_tips: int = 5) -> tuple[Floats, Faces32]:
    """A flat star prism centred at the origin, lying in the xy plane.

    Args:
        outer_radius: tip radius in metres.
        inner_ratio: inner (notch) radius / outer radius.
        thickness: extent along z in metres.
        n_tips: number of tips.

    Returns:
        vertices (4 n_tips + 2, 3) float64 metres, faces (8 n_tips, 3) int32, outward-facing.
    """
    if outer_radius <= 0 or thickness <= 0 or not 0 < inner_ratio < 1 or n_tips < 3:
        raise ValueError("star_mesh needs outer_radius > 0, thickness > 0, 0 < inner_ratio < 1, n_tips >= 3")
    k = 2 * n_tips
    angles = np.pi / 2 + np.arange(k) * np.pi / n_tips
    radii = np.where(np.arange(k) % 2 == 0, outer_radius, outer_radius * inner_ratio)
    ring = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    h = thickness / 2
    top = np.column_stack([ring, np.full(k, h)])
    bottom = np.column_stack([ring, np.full(k, -h)])
    vertices = np.vstack([top, bottom, [[0, 0, h], [0, 0, -h]]])
    ct, cb = 2 * k, 2 * k + 1
    i = np.arange(k)
    j = (i + 1) % k
    faces = np.vstack([
        np.column_stack([np.full(k, ct), i, j]),                 # top fan (counter-clockwise from +z)
        np.column_stack([np.full(k, cb), k + j, k + i]),         # bottom fan
        np.column_stack([i, k + i, k + j]),                      # side quads, two triangles each
        np.column_stack([i, k + j, j]),
    ])
    return vertices, faces.astype(np.int32)


def ray_mesh_hit(origin: Floats, direction: Floats, vertices: Floats,
                 faces: Indices) -> Floats | None:
    """First intersection of a ray with a triangle mesh (Moller-Trumbore, both faces count).

    Args:
        origin: (3,) ray origin, metres, scene frame.
        direction: (3,) ray direction (any length > 0), scene frame.
        vertices: (V, 3) metres, scene frame.  faces: (F, 3) int.

    Returns:
        (3,) the nearest hit point in front of the origin, or None when the ray misses.
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-15
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - tri[:, 0]
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    if not np.any(hit):
        return None
    return o + np.min(t[hit]) * d


def grid_spacing(query_points: Floats) -> float:
    """Median nearest-neighbour distance of the query points in the xy plane (metres); 5 mm for one point."""
    xy = np.asarray(query_points)[:, :2]
    if len(xy) < 2:
        return 0.005
    dist, _ = cKDTree(xy).query(xy, k=2)
    return float(np.median(dist[:, 1]))


def pick_query_point(ray_origin: Floats, ray_direction: Floats, query_points: Floats,
                     tissue_vertices: Floats, tissue_faces: Indices) -> int | None:
    """The query point a click ray selects.

    The ray hits the tissue surface if it can (the query point under the hit, nearest in xy), otherwise the
    plane of the query grid (z = mean z of the query points). A hit farther than 1.5 grid spacings from every
    query point selects nothing.

    Args:
        ray_origin, ray_direction: (3,) click ray in the scene frame (viser's SceneNodePointerEvent).
        query_points: (N, 3) metres, scene frame.
        tissue_vertices: (V, 3) metres, scene frame.  tissue_faces: (F, 3) int.

    Returns:
        Index into ``query_points``, or None.
    """
    q = np.asarray(query_points, dtype=np.float64)
    hit = ray_mesh_hit(ray_origin, ray_direction, tissue_vertices, tissue_faces) if len(tissue_faces) else None
    if hit is None:
        o = np.asarray(ray_origin, dtype=np.float64)
        d = np.asarray(ray_direction, dtype=np.float64)
        if abs(d[2]) < 1e-12:
            return None
        t = (q[:, 2].mean() - o[2]) / d[2]
        if t <= 0:
            return None
        hit = o + t * d
    dist = np.hypot(q[:, 0] - hit[0], q[:, 1] - hit[1])
    j = int(np.argmin(dist))
    return j if dist[j] <= 1.5 * grid_spacing(q) else None


def half_plane_polygon(xy_min: Floats, xy_max: Floats, plane: tuple[float, float, float]) -> Floats:
    """The part of an axis-aligned rectangle on the lifted side a x + b y >= c (Sutherland-Hodgman clip).

    Args:
        xy_min, xy_max: (2,) rectangle corners, metres.
        plane: (a, b, c) with (a, b) a unit vector.

    Returns:
        (k, 2) convex polygon vertices in counter-clockwise order; k = 0 when nothing is lifted.
    """
    a, b, c = plane
    corners = np.array([[xy_min[0], xy_min[1]], [xy_max[0], xy_min[1]],
                        [xy_max[0], xy_max[1]], [xy_min[0], xy_max[1]]], dtype=np.float64)
    sd = corners @ np.array([a, b]) - c
    out: list[Floats] = []
    for i in range(4):
        p, r = corners[i], corners[(i + 1) % 4]
        sp, sr = sd[i], sd[(i + 1) % 4]
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sr >= 0):
            out.append(p + (sp / (sp - sr)) * (r - p))
    return np.array(out).reshape(-1, 2)


def fan_triangles(n_vertices: int) -> Faces32:
    """(n - 2, 3) int32 fan triangulation of a convex polygon with n vertices."""
    i = np.arange(1, max(n_vertices - 1, 1))
    return np.column_stack([np.zeros_like(i), i, i + 1]).astype(np.int32)


def hinge_quad(xy_min: Floats, xy_max: Floats, plane: tuple[float, float, float],
               height: float, z0: float) -> tuple[Floats, Faces32] | None:
    """The retraction plane drawn as a vertical rectangle over the hinge line inside the rectangle.

    Args:
        xy_min, xy_max: (2,) rectangle that bounds the drawing, metres.
        plane: (a, b, c), the hinge line a x + b y = c on S.
        height: rectangle height above ``z0``, metres.  z0: base height, metres.

    Returns:
        vertices (4, 3), faces (2, 3) int32; None when the hinge line misses the rectangle.
    """
    a, b, c = plane
    normal = np.array([a, b])
    direction = np.array([-b, a])
    foot = c * normal
    # The line's parameter range inside the rectangle (slab clipping per axis).
    lo, hi = -np.inf, np.inf
    for k in range(2):
        if abs(direction[k]) < 1e-12:
            if not xy_min[k] <= foot[k] <= xy_max[k]:
                return None
            continue
        t1 = (xy_min[k] - foot[k]) / direction[k]
        t2 = (xy_max[k] - foot[k]) / direction[k]
        lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
    if hi <= lo:
        return None
    p0, p1 = foot + lo * direction, foot + hi * direction
    vertices = np.array([[*p0, z0], [*p1, z0], [*p1, z0 + height], [*p0, z0 + height]])
    return vertices, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)


def ring_segments(centres: Floats, radii: Floats, *, n: int = 32) -> Floats:
    """Horizontal circles as line segments.

    Args:
        centres: (D, 3) metres.  radii: (D,) metres.  n: segments per circle.

    Returns:
        (D n, 2, 3) float64 segment end points (viser's ``add_line_segments`` layout).
    """
    ang = np.linspace(0, 2 * np.pi, n + 1)
    circle = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    pts = np.asarray(centres)[:, None, :] + np.asarray(radii)[:, None, None] * circle[None]
    return np.stack([pts[:, :-1], pts[:, 1:]], axis=2).reshape(-1, 2, 3)


def grid_raster(query_points: Floats, *, pixels_per_cell: int = 8) -> tuple[Indices, Floats, Floats]:
    """Which query point each pixel of a top-down image of the grid shows (nearest in xy).

    The heat map is drawn as one unlit image lying on S, so it keeps its true colours under any lighting and
    stays flat from any view angle. A pixel shows its nearest query point if that lies within half a grid
    spacing per axis (a regular grid tiles completely), else nothing.

    Args:
        query_points: (N, 3) metres, scene frame.
        pixels_per_cell: image pixels per grid spacing.

    Returns:
        index (H, W) int64 into ``query_points`` (-1: empty), row 0 at the smallest y (viser images follow the
        OpenCV convention: image rows grow along the local +y axis); xy_min (2,), xy_max (2,) metres, the
        image's extent in the scene.
    """
    q = np.asarray(query_points, dtype=np.float64)[:, :2]
    spacing = grid_spacing(query_points)
    xy_min = q.min(axis=0) - spacing / 2
    xy_max = q.max(axis=0) + spacing / 2
    pixel = spacing / pixels_per_cell
    w, h = (int(np.ceil(e / pixel)) for e in xy_max - xy_min)
    xy_max = xy_min + pixel * np.array([w, h])
    xs = xy_min[0] + (np.arange(w) + 0.5) * pixel
    ys = xy_min[1] + (np.arange(h) + 0.5) * pixel
    px, py = np.meshgrid(xs, ys, indexing="xy")
    centres = np.column_stack([px.ravel(), py.ravel()])
    _, nearest = cKDTree(q).query(centres)
    near = np.all(np.abs(centres - q[nearest]) <= spacing * 0.5 + 1e-9, axis=1)
    index = np.where(near, nearest, -1).reshape(h, w)
    return index, xy_min, xy_max


def pull_arc(grasp: Floats, plane: tuple[float, float, float], z0: float, *, angle: float = np.pi / 2,
             n: int = 12) -> Floats:
    """The path of the grasp point when the lifted side folds ``angle`` about the hinge line.

    With n = (a, b, 0) the plane's normal, d = n . g - c the grasp's distance from the hinge and
    t = g_z - z0 its height, the grasp at fold angle theta is
    h + d (cos theta n + sin theta z) + t (-sin theta n + cos theta z), h the hinge foot on S: a quarter
    circle up and back over the hinge (the goal shape of SPEC section 5, drawn for its grasp point).

    Args:
        grasp: (3,) metres, scene frame, on the lifted side.  plane: (a, b, c), (a, b) a unit vector.
        z0: height of S.  angle: fold angle, rad.  n: segments.

    Returns:
        (n + 1, 3) float64 points from the grasp to its folded position.
    """
    g = np.asarray(grasp, dtype=np.float64)
    a, b, c = plane
    normal = np.array([a, b, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    d = float(normal[:2] @ g[:2] - c)
    t = float(g[2] - z0)
    foot = np.array([*(g[:2] - d * normal[:2]), z0])
    theta = np.linspace(0.0, angle, n + 1)[:, None]
    return foot + d * (np.cos(theta) * normal + np.sin(theta) * up) + t * (-np.sin(theta) * normal + np.cos(theta) * up)


def framing(lo: Floats, hi: Floats, z0: float, away_from_xy: Floats | None = None,
            *, top: bool = False) -> tuple[Floats, Floats]:
    """A camera (eye, look-at target) that frames the footprint [lo, hi] on S.

    The eye is above and to the side of the footprint, on the side opposite ``away_from_xy`` (the arm's
    base, so the arm stands behind the tissue rather than in front of the view); from -y when that is
    None. ``top`` looks straight down.
    """
    extent = float(np.max(hi - lo))
    centre = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, z0])
    if top:
        return centre + np.array([0.0, -1e-3 * extent, 1.5 * extent]), centre
    side = np.array([0.0, -1.0])
    if away_from_xy is not None:
        offset = centre[:2] - np.asarray(away_from_xy, dtype=np.float64)
        if np.linalg.norm(offset) > 1e-9:
            side = offset / np.linalg.norm(offset)
    return centre + np.array([*(0.85 * extent * side), 0.95 * extent]), centre


@dataclass(frozen=True)
class Viewpoint:
    """A 3D view's camera: where it is, where it looks, which way is up on screen, its vertical field of view.

    Attributes:
        eye, target: (3,) metres, scene frame.  up: (3,) unit vector, scene frame (screen up).
        fov_rad: vertical field of view, radians.
    """

    eye: Floats
    target: Floats
    up: Floats
    fov_rad: float


def vertical_fov(fy: float, height: int) -> float:
    """Vertical field of view (radians) of a pinhole camera with focal length ``fy`` pixels, ``height`` rows."""
    return float(2.0 * np.arctan2(height / 2.0, fy))


def camera_viewpoint(camera_to_scene: Floats, fy: float, height: int, centre: Floats) -> Viewpoint:
    """The 3D view that sees what a depth camera sees: its pose and its vertical field of view.

    The eye is the camera's centre, the view looks along its optical axis (+z, OpenCV) and screen up is the
    camera's image up (-y), so the picture is turned as the camera's image is; the look-at target is the
    point of that axis nearest ``centre`` (the view then orbits about the tissue). A principal point off
    the image centre is not reproduced (a 3D view's is always centred): a shift of (c - size / 2) pixels.

    Args:
        camera_to_scene: (4, 4) camera -> scene transform, OpenCV axes.
        fy: focal length, pixels.  height: image height, pixels.
        centre: (3,) metres, scene frame: what the view orbits about.
    """
    rotation = np.asarray(camera_to_scene, dtype=np.float64)[:3, :3]
    eye = np.asarray(camera_to_scene, dtype=np.float64)[:3, 3]
    forward, up = rotation[:, 2], -rotation[:, 1]
    distance = max(float((np.asarray(centre, dtype=np.float64) - eye) @ forward), 1e-3)
    return Viewpoint(eye.copy(), eye + distance * forward, up.copy(), vertical_fov(fy, height))


def clear_direction(point_xy: Floats, others_xy: Floats, radius: float, *,
                    prefer: Floats | None = None, n_directions: int = 16) -> Floats:
    """(2,) unit xy direction from ``point_xy`` most clear of ``others_xy`` ((k, 2) metres) within ``radius``:
    where a label of the point can go without covering them. Each point within ``radius`` weighs
    max(0, cos a)^4 / d against a direction (a: its angle from the direction, d: its distance); the direction
    of least weight wins, ties going to the one nearest ``prefer`` ((2,), e.g. towards the middle of the
    view; default +x, a label reads rightwards)."""
    p = np.asarray(point_xy, dtype=np.float64)[:2]
    offsets = np.asarray(others_xy, dtype=np.float64).reshape(-1, 2)[:, :2] - p
    dist = np.linalg.norm(offsets, axis=1)
    keep = (dist < radius) & (dist > 1e-12)
    angles = 2 * np.pi * np.arange(n_directions) / n_directions
    directions = np.column_stack([np.cos(angles), np.sin(angles)])
    towards = np.array([1.0, 0.0]) if prefer is None or np.linalg.norm(prefer) < 1e-12 else np.asarray(prefer)[:2]
    weight = np.zeros(n_directions)
    if np.any(keep):
        cosines = (offsets[keep] / dist[keep, None]) @ directions.T
        weight = (np.maximum(cosines, 0.0) ** 4 / dist[keep, None]).sum(axis=0)
    order = np.lexsort((-(directions @ towards), np.round(weight, 9)))
    return directions[order[0]]
