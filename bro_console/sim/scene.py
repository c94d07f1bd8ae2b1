"""A random tissue scene: primitive, material, tet mesh, query grid and attachment discs (paper Sec. VI).

Everything random is drawn from ``np.random.default_rng(seed)`` in a fixed order (Young's modulus, length,
width (BOX), thickness, aspect (ELLIPSOID), disc count, disc centres), so a seed gives a bit-identical scene.

Geometry (metres, scene frame): the tissue rests on the resection surface z = 0, footprint centred on the
origin. BOX: length x width rectangle, both ~ U(length_range_m); CYLINDER: a disc of diameter
~ U(length_range_m); ELLIPSOID: an elliptical cap, x diameter ~ U(length_range_m), y diameter = aspect
times that, apex height = the drawn thickness.

Query grid Q: a regular grid at z = 0 with ``query.spacing_m`` covering the footprint's bounding box grown
by ``query.margin_m``, centred on the origin; index = row * n_columns + column (rows along y).

Attachment discs: centres uniform over the footprint shrunk by the disc's expected radius
(spacing sqrt(k / pi), at most half the footprint's smaller half-extent); the attachment points are the k
query points nearest the centre (paper rule); the disc radius is the distance to the farthest of them, so
the disc covers its points; the disc pins every bottom mesh node within that radius (at least the nearest
bottom node, so a disc always holds the tissue).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.sim.config import SceneConfig
from bro_console.sim.mesh import TetMesh, box_mesh, cylinder_mesh, ellipsoid_mesh


@dataclass(frozen=True, eq=False)
class AttachmentDisc:
    """One circular attachment between the tissue's bottom face and the resection surface.

    Attributes:
        centre: (2,) float64, metres, scene frame (on z = 0).
        radius_m: disc radius, metres.
        point_indices: (k,) int64 indices of its attachment points in the query grid.
        node_indices: (m,) int64 bottom mesh nodes the disc pins, m >= 1.
    """

    centre: np.ndarray
    radius_m: float
    point_indices: np.ndarray
    node_indices: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    """A sampled tissue scene. Build with :meth:`Scene.sample`.

    Attributes:
        config: the scene configuration it was drawn from.
        seed: the seed it was drawn with.
        primitive: "box", "cylinder" or "ellipsoid".
        youngs_modulus_pa, poisson_ratio, density_kg_m3: material.
        length_m: x extent (diameter for CYLINDER / ELLIPSOID); width_m: y extent; thickness_m: height.
        aspect: ELLIPSOID y / x diameter ratio (1 otherwise).
        mesh: the rest tet mesh.
        query_points: (N, 3) float64, metres, scene frame, z = 0.
        grid_shape: (rows, columns) of the query grid, rows * columns = N.
        discs: the attachment discs at sampling time.
    """

    config: SceneConfig
    seed: int
    primitive: str
    youngs_modulus_pa: float
    poisson_ratio: float
    density_kg_m3: float
    length_m: float
    width_m: float
    thickness_m: float
    aspect: float
    mesh: TetMesh
    query_points: np.ndarray
    grid_shape: tuple[int, int]
    discs: tuple[AttachmentDisc, ...]

    @classmethod
    def sample(cls, config: SceneConfig, seed: int) -> "Scene":
        """Draw a scene from ``config`` with ``np.random.default_rng(seed)``."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        rng = np.random.default_rng(int(seed))
        t = config.tissue
        modulus = max(float(rng.normal(t.youngs_modulus_mean_pa, t.youngs_modulus_std_pa)), t.youngs_modulus_min_pa)
        length = float(rng.uniform(*t.length_range_m))
        width = float(rng.uniform(*t.length_range_m)) if t.primitive == "box" else length
        thickness = float(rng.uniform(*t.thickness_range_m))
        aspect = 1.0
        if t.primitive == "ellipsoid":
            aspect = float(rng.uniform(*t.aspect_range))
            width = aspect * length
        n_tets = config.mesh.target_tets
        if t.primitive == "box":
            mesh = box_mesh(length, width, thickness, n_tets)
        elif t.primitive == "cylinder":
            mesh = cylinder_mesh(length, thickness, n_tets)
        else:
            mesh = ellipsoid_mesh(length, aspect, thickness, n_tets)

        query_points, grid_shape = query_grid(length / 2, width / 2, config.query.spacing_m, config.query.margin_m)
        n_discs = int(rng.integers(config.discs.count_min, config.discs.count_max + 1))
        k = min(config.discs.points_per_disc, query_points.shape[0])
        inset = min(config.query.spacing_m * np.sqrt(k / np.pi), 0.25 * min(length, width))
        bottom = mesh.bottom_nodes()
        discs = []
        for _ in range(n_discs):
            centre = _sample_in_footprint(rng, t.primitive, length / 2 - inset, width / 2 - inset)
            discs.append(_make_disc(centre, query_points, k, mesh, bottom))
        return cls(
            config, int(seed), t.primitive, modulus, t.poisson_ratio, t.density_kg_m3,
            length, width, thickness, aspect, mesh, query_points, grid_shape, tuple(discs),
        )

    def in_footprint(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: which points (n, 2 or 3), metres, lie over the tissue's rest footprint."""
        return footprint_contains(self.primitive, self.length_m / 2, self.width_m / 2, points)


def footprint_contains(primitive: str, half_x: float, half_y: float, points: np.ndarray) -> np.ndarray:
    """(n,) bool: points (n, 2 or 3), metres, inside the rectangle (BOX) or ellipse (others) footprint."""
    p = np.asarray(points, dtype=np.float64)
    if primitive == "box":
        return (np.abs(p[:, 0]) <= half_x) & (np.abs(p[:, 1]) <= half_y)
    return (p[:, 0] / half_x) ** 2 + (p[:, 1] / half_y) ** 2 <= 1.0


def query_grid(half_x: float, half_y: float, spacing_m: float, margin_m: float) -> tuple[np.ndarray, tuple[int, int]]:
    """The query grid covering [-half_x - margin, half_x + margin] x [same in y] at z = 0.

    Returns:
        points: (rows * columns, 3) float64, metres, scene frame; index = row * columns + column.
        (rows, columns).
    """
    columns = int(np.floor(2 * (half_x + margin_m) / spacing_m + 1e-9)) + 1
    rows = int(np.floor(2 * (half_y + margin_m) / spacing_m + 1e-9)) + 1
    xs = (np.arange(columns) - (columns - 1) / 2) * spacing_m
    ys = (np.arange(rows) - (rows - 1) / 2) * spacing_m
    gx, gy = np.meshgrid(xs, ys)
    points = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    return points, (rows, columns)


def _sample_in_footprint(rng: np.random.Generator, primitive: str, half_x: float, half_y: float) -> np.ndarray:
    """A uniform point (2,) in the footprint with half-extents (half_x, half_y), by rejection."""
    while True:
        point = rng.uniform(-1.0, 1.0, size=2) * (half_x, half_y)
        if primitive == "box" or (point[0] / half_x) ** 2 + (point[1] / half_y) ** 2 <= 1.0:
            return point


def _make_disc(centre: np.ndarray, query_points: np.ndarray, k: int, mesh: TetMesh, bottom: np.ndarray) -> AttachmentDisc:
    distance = np.linalg.norm(query_points[:, :2] - centre, axis=1)
    points = np.sort(np.argsort(distance, kind="stable")[:k]).astype(np.int64)
    radius = float(distance[points].max())
    node_distance = np.linalg.norm(mesh.nodes[bottom, :2] - centre, axis=1)
    nodes = bottom[node_distance <= radius]
    if nodes.size == 0:
        nodes = bottom[[int(np.argmin(node_distance))]]
    return AttachmentDisc(centre, radius, points, np.sort(nodes).astype(np.int64))
