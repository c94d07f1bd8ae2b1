"""Tetrahedral tissue meshes for the simulator (SPEC section 6: BOX, CYLINDER, ELLIPSOID primitives).

Frame and units: metres, scene frame. The resection surface is the plane z = 0 and the tissue rests on
it, z in [0, height]; the footprint is centred on the origin.

Generator (deterministic, no external tools): the footprint is triangulated in 2D (boundary points at
spacing ``h`` along the outline, a hexagonal lattice of interior points, three Laplacian smoothing passes,
Delaunay), then extruded into ``nz`` prism layers whose top follows the height profile of the primitive.
Each prism (bottom a < b < c by node index, top A, B, C) is cut into the three tetrahedra
(a, b, c, C), (a, b, B, C), (a, A, B, C): every quad side is split through its lowest-index vertex, so
neighbouring prisms agree on the shared diagonal and the mesh is conforming. Node ids are layer-major
(``layer * n_footprint + point``), so the bottom layer z = 0 holds ids ``0 .. n_footprint - 1``.

API::

    mesh = box_mesh(length_m, width_m, thickness_m, target_tets)
    mesh = cylinder_mesh(diameter_m, thickness_m, target_tets)
    mesh = ellipsoid_mesh(diameter_m, aspect, height_m, target_tets)
    mesh.nodes (V, 3) float64; mesh.tets (T, 4) int64, det > 0
    mesh.surface_faces() (F, 3) int64, outward normals; mesh.bottom_nodes(); mesh.volumes(); mesh.quality()

``target_tets`` is met approximately (within about 25 %).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import numpy as np
from scipy.spatial import Delaunay

_SMOOTHING_PASSES = 3
_RIM_FRACTION = 0.4  # ellipsoid cap height at the rim / apex height, keeps rim tets from degenerating


@dataclass(frozen=True)
class MeshQuality:
    """Element quality of a tet mesh.

    Attributes:
        min_dihedral_deg, mean_dihedral_deg: smallest / mean dihedral angle over all tets (equilateral 70.5).
        min_mean_ratio, mean_mean_ratio: the mean-ratio measure 12 (3 V)^(2/3) / sum(edge^2), 1 for a
            regular tet, -> 0 for a degenerate one.
    """

    min_dihedral_deg: float
    mean_dihedral_deg: float
    min_mean_ratio: float
    mean_mean_ratio: float


@dataclass(frozen=True, eq=False)
class TetMesh:
    """A linear tetrahedral mesh.

    Attributes:
        nodes: (V, 3) float64, metres, scene frame (rest positions).
        tets: (T, 4) int64 node indices, positively oriented: det[x1 - x0, x2 - x0, x3 - x0] > 0.
    """

    nodes: np.ndarray
    tets: np.ndarray

    def __post_init__(self) -> None:
        nodes = np.ascontiguousarray(self.nodes, dtype=np.float64)
        tets = np.ascontiguousarray(self.tets, dtype=np.int64)
        if nodes.ndim != 2 or nodes.shape[1] != 3:
            raise ValueError(f"nodes must have shape (V, 3), got {nodes.shape}")
        if tets.ndim != 2 or tets.shape[1] != 4 or tets.shape[0] == 0:
            raise ValueError(f"tets must have shape (T, 4) with T > 0, got {tets.shape}")
        if not np.all(np.isfinite(nodes)):
            raise ValueError("nodes must be finite")
        if tets.min() < 0 or tets.max() >= nodes.shape[0]:
            raise ValueError(f"tets must index nodes in [0, {nodes.shape[0]}), got [{tets.min()}, {tets.max()}]")
        signed = _signed_volumes(nodes, tets)
        if np.any(signed <= 0.0):
            bad = int(np.argmin(signed))
            raise ValueError(f"tets must be positively oriented, tet {bad} has signed volume {signed[bad]:.3e}")
        nodes.flags.writeable = False
        tets.flags.writeable = False
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "tets", tets)

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_tets(self) -> int:
        return int(self.tets.shape[0])

    def volumes(self) -> np.ndarray:
        """(T,) float64 rest volumes in m^3."""
        return _signed_volumes(self.nodes, self.tets)

    def surface_faces(self) -> np.ndarray:
        """(F, 3) int64 boundary triangles, counter-clockwise seen from outside (outward normals). Cached."""
        return self._surface_faces

    @cached_property
    def _surface_faces(self) -> np.ndarray:
        # Outward faces of a positively oriented tet (v0, v1, v2, v3).
        local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
        faces = self.tets[:, local].reshape(-1, 3)
        key = np.sort(faces, axis=1)
        _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        boundary = faces[counts[inverse.ravel()] == 1]
        boundary.flags.writeable = False
        return boundary

    def bottom_nodes(self) -> np.ndarray:
        """(k,) int64 indices of the nodes on the resection surface z == 0."""
        return np.flatnonzero(self.nodes[:, 2] == 0.0).astype(np.int64)

    def quality(self) -> MeshQuality:
        """Dihedral angles and mean-ratio quality of all tets."""
        x = self.nodes[self.tets]  # (T, 4, 3)
        local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
        normals = []
        for f in local:
            a, b, c = x[:, f[0]], x[:, f[1]], x[:, f[2]]
            n = np.cross(b - a, c - a)
            normals.append(n / np.linalg.norm(n, axis=1, keepdims=True))
        dihedral = []
        for i in range(4):
            for j in range(i + 1, 4):
                cos = -np.einsum("ij,ij->i", normals[i], normals[j])
                dihedral.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        angles = np.stack(dihedral, axis=1)
        edges = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
        sq = sum(np.sum((x[:, i] - x[:, j]) ** 2, axis=1) for i, j in edges)
        ratio = 12.0 * (3.0 * self.volumes()) ** (2.0 / 3.0) / sq
        return MeshQuality(float(angles.min()), float(angles.mean()), float(ratio.min()), float(ratio.mean()))


def _signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    x = nodes[tets]
    return np.linalg.det(x[:, 1:] - x[:, :1]) / 6.0


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not np.isfinite(value) or value <= 0.0:
            raise ValueError(f"{name} must be a positive finite number, got {value}")


def _check_target(target_tets: int) -> None:
    if int(target_tets) != target_tets or target_tets < 24:
        raise ValueError(f"target_tets must be an integer >= 24, got {target_tets}")


def _resample_closed(curve: np.ndarray, spacing: float) -> np.ndarray:
    """Points at (about) equal arc-length spacing along a densely sampled closed curve (n, 2)."""
    closed = np.vstack([curve, curve[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(8, int(round(s[-1] / spacing)))
    t = np.arange(n) * (s[-1] / n)
    return np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], axis=1)


def _rectangle_outline(half_x: float, half_y: float, spacing: float) -> np.ndarray:
    nx = max(2, int(round(2 * half_x / spacing)))
    ny = max(2, int(round(2 * half_y / spacing)))
    xs = np.linspace(-half_x, half_x, nx + 1)
    ys = np.linspace(-half_y, half_y, ny + 1)
    return np.vstack(
        [
            np.stack([xs[:-1], np.full(nx, -half_y)], axis=1),
            np.stack([np.full(ny, half_x), ys[:-1]], axis=1),
            np.stack([xs[::-1][:-1], np.full(nx, half_y)], axis=1),
            np.stack([np.full(ny, -half_x), ys[::-1][:-1]], axis=1),
        ]
    )


def _ellipse_outline(a: float, b: float, spacing: float) -> np.ndarray:
    theta = np.linspace(0.0, 2 * np.pi, 4096, endpoint=False)
    return _resample_closed(np.stack([a * np.cos(theta), b * np.sin(theta)], axis=1), spacing)


def _footprint(outline: np.ndarray, inside: Callable[[np.ndarray], np.ndarray], spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate a convex footprint: returns points (N, 2) with the outline first, triangles (M, 3)."""
    lo, hi = outline.min(axis=0), outline.max(axis=0)
    row = spacing * np.sqrt(3.0) / 2.0
    js = np.arange(int(np.floor(lo[1] / row)), int(np.ceil(hi[1] / row)) + 1)
    is_ = np.arange(int(np.floor(lo[0] / spacing)) - 1, int(np.ceil(hi[0] / spacing)) + 2)
    ii, jj = np.meshgrid(is_, js)
    lattice = np.stack([(ii + 0.5 * (jj % 2)) * spacing, jj * row], axis=-1).reshape(-1, 2)
    lattice = lattice[inside(lattice)]
    dist = np.min(np.linalg.norm(lattice[:, None, :] - outline[None, :, :], axis=2), axis=1)
    interior = lattice[dist > 0.6 * spacing]
    nb = outline.shape[0]
    points = np.vstack([outline, interior])
    for _ in range(_SMOOTHING_PASSES):
        tri = Delaunay(points).simplices
        edges = np.vstack([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        edges = np.unique(np.sort(edges, axis=1), axis=0)
        edges = np.vstack([edges, edges[:, ::-1]])
        total = np.zeros_like(points)
        np.add.at(total, edges[:, 0], points[edges[:, 1]])
        count = np.bincount(edges[:, 0], minlength=points.shape[0])[:, None]
        points[nb:] = total[nb:] / count[nb:]
    tri = Delaunay(points).simplices.astype(np.int64)
    p = points[tri]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    area = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    tri = tri[np.abs(area) > 1e-9 * spacing**2]
    return points, tri


def _extrude(points: np.ndarray, tris: np.ndarray, top: np.ndarray, nz: int) -> TetMesh:
    """Extrude a footprint into nz prism layers between z = 0 and z = top (N,), 3 tets per prism."""
    n = points.shape[0]
    frac = np.arange(nz + 1) / nz
    nodes = np.concatenate(
        [np.column_stack([points, f * top]) for f in frac], axis=0
    )
    nodes[:n, 2] = 0.0
    tri = np.sort(tris, axis=1)
    layers = []
    for k in range(nz):
        a, b, c = (tri[:, i] + k * n for i in range(3))
        A, B, C = a + n, b + n, c + n
        layers.append(np.stack([np.stack([a, b, c, C], 1), np.stack([a, b, B, C], 1), np.stack([a, A, B, C], 1)], 1))
    tets = np.concatenate(layers, axis=0).reshape(-1, 4)
    neg = _signed_volumes(nodes, tets) < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    return TetMesh(nodes, tets)


def _layout(area: float, height: float, target_tets: int) -> tuple[float, int]:
    """Footprint spacing h and layer count nz giving about target_tets with layer height close to h."""
    best: tuple[float, float, int] | None = None
    for nz in range(2, 13):
        # 2D Delaunay of a hex lattice has ~ 2 A / (sqrt(3)/2 h^2) triangles; 3 tets per prism.
        h = np.sqrt(3.0 * nz * 2.0 * area / (np.sqrt(3.0) / 2.0) / target_tets)
        mismatch = abs(np.log(height / nz / h))
        if best is None or mismatch < best[0]:
            best = (mismatch, float(h), nz)
    assert best is not None
    return best[1], best[2]


def _generate(
    area: float,
    height: float,
    target_tets: int,
    outline: Callable[[float], np.ndarray],
    inside: Callable[[np.ndarray], np.ndarray],
    top: Callable[[np.ndarray], np.ndarray],
) -> TetMesh:
    h, nz = _layout(area, height, target_tets)
    for _ in range(2):  # one correction of h from the achieved count
        points, tris = _footprint(outline(h), inside, h)
        n_tets = 3 * nz * tris.shape[0]
        if abs(n_tets / target_tets - 1.0) < 0.1:
            break
        h *= np.sqrt(n_tets / target_tets)
    return _extrude(points, tris, top(points), nz)


def box_mesh(length_m: float, width_m: float, thickness_m: float, target_tets: int) -> TetMesh:
    """BOX: x in [-length/2, length/2], y in [-width/2, width/2], z in [0, thickness]. About target_tets tets."""
    _check_positive(length_m=length_m, width_m=width_m, thickness_m=thickness_m)
    _check_target(target_tets)
    hx, hy = length_m / 2.0, width_m / 2.0
    return _generate(
        length_m * width_m,
        thickness_m,
        target_tets,
        lambda h: _rectangle_outline(hx, hy, h),
        lambda p: (np.abs(p[:, 0]) < hx) & (np.abs(p[:, 1]) < hy),
        lambda p: np.full(p.shape[0], thickness_m),
    )


def cylinder_mesh(diameter_m: float, thickness_m: float, target_tets: int) -> TetMesh:
    """CYLINDER: a disc-shaped slab of the given diameter centred on the origin, z in [0, thickness]."""
    _check_positive(diameter_m=diameter_m, thickness_m=thickness_m)
    _check_target(target_tets)
    r = diameter_m / 2.0
    return _generate(
        np.pi * r * r,
        thickness_m,
        target_tets,
        lambda h: _ellipse_outline(r, r, h),
        lambda p: np.hypot(p[:, 0], p[:, 1]) < r,
        lambda p: np.full(p.shape[0], thickness_m),
    )


def ellipsoid_height(points_xy: np.ndarray, diameter_m: float, aspect: float, height_m: float) -> np.ndarray:
    """Top surface z of the ELLIPSOID cap at footprint points (n, 2), metres.

    z = H sqrt(1 - (1 - m^2) rho^2), rho^2 = (x / a)^2 + (y / b)^2, a = D / 2, b = aspect D / 2, with the
    rim height m H (m = 0.4) so the rim tets keep a finite thickness. Volume: 2 pi a b H (1 - m^3) / (3 (1 - m^2)).
    """
    a, b = diameter_m / 2.0, aspect * diameter_m / 2.0
    rho2 = np.clip((points_xy[:, 0] / a) ** 2 + (points_xy[:, 1] / b) ** 2, 0.0, 1.0)
    return height_m * np.sqrt(1.0 - (1.0 - _RIM_FRACTION**2) * rho2)


def ellipsoid_volume(diameter_m: float, aspect: float, height_m: float) -> float:
    """Analytic volume (m^3) of the ELLIPSOID cap of :func:`ellipsoid_height`."""
    a, b, m = diameter_m / 2.0, aspect * diameter_m / 2.0, _RIM_FRACTION
    return float(2.0 * np.pi * a * b * height_m * (1.0 - m**3) / (3.0 * (1.0 - m**2)))


def ellipsoid_mesh(diameter_m: float, aspect: float, height_m: float, target_tets: int) -> TetMesh:
    """ELLIPSOID: a hemisphere-like cap on an elliptical footprint (x semi-axis D/2, y semi-axis aspect D/2).

    Flat bottom on z = 0, apex height height_m, rim height 0.4 height_m (see :func:`ellipsoid_height`).
    """
    _check_positive(diameter_m=diameter_m, height_m=height_m)
    if not (np.isfinite(aspect) and 0.0 < aspect <= 1.0):
        raise ValueError(f"aspect must be in (0, 1], got {aspect}")
    _check_target(target_tets)
    a, b = diameter_m / 2.0, aspect * diameter_m / 2.0
    return _generate(
        np.pi * a * b,
        height_m,
        target_tets,
        lambda h: _ellipse_outline(a, b, h),
        lambda p: (p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 < 1.0,
        lambda p: ellipsoid_height(p, diameter_m, aspect, height_m),
    )
