"""Retraction planning (paper Sec. "Bayesian Retraction Optimization", SPEC section 5).

A retraction is a vertical plane a x + b y = c through the resection surface S (z = 0), (a, b) a unit
normal. Points with a x + b y >= c (the lifted side) are rotated up by ``angle`` (90 degrees in the
paper) about the plane's line on S; the rest stay. The plane is chosen by random sampling to solve

    minimise  sum_{x in Q_0} p(y = 1 | x)   s.t.  q* in Q_0,   Q_0 = {x in Q : a x + b y >= c},

i.e. lift as little probably-attached tissue as possible while exposing the acquisition point q*.

Two plane families (:data:`PLANE_FAMILIES`):

- ``"centre"`` (the paper's, the default): a x1 + b x2 = 0 in tissue-centred coordinates, i.e. the plane
  passes through the tissue's centre x_c (c = n . x_c) and only the direction theta is optimised. It lifts
  about half of the tissue. With d = q* - x_c, q* is lifted with ``clearance`` to spare iff
  n . d >= clearance, i.e. theta within arccos(clearance / |d|) of atan2(d); candidates are drawn
  uniformly on that arc. When |d| <= clearance no direction gives the clearance and the constraint is
  relaxed to n . d >= 0 (a half circle; the whole circle when q* is the centre).
- ``"free"`` (an extension, not the paper's method): the offset c is free as well. Candidates: theta ~
  U[0, 2 pi), c ~ U[c_min, n . q* - clearance], c_min = min_j n . q_j - clearance. Its minimiser tends to
  lift thin strips along the tissue's edge.

The clearance (default 5 mm) keeps q* strictly inside the lifted side: a point on the hinge line would
not be exposed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RetractionPlane:
    """Vertical retraction plane a x + b y = c; the lifted side is a x + b y >= c.

    Attributes:
        normal: (a, b), a unit vector in the surface plane pointing into the lifted side.
        offset: c, metres.
    """

    normal: tuple[float, float]
    offset: float

    def __post_init__(self) -> None:
        a, b = (float(v) for v in self.normal)
        norm = np.hypot(a, b)
        if not (np.isfinite(norm) and np.isfinite(self.offset)) or norm < 1e-12:
            raise ValueError(f"RetractionPlane needs a finite non-zero normal and offset, got {self.normal}, {self.offset}")
        if abs(norm - 1.0) > 1e-9:
            raise ValueError(f"RetractionPlane normal must be a unit vector, got norm {norm}")
        object.__setattr__(self, "normal", (a, b))
        object.__setattr__(self, "offset", float(self.offset))

    @classmethod
    def from_coefficients(cls, a: float, b: float, c: float) -> "RetractionPlane":
        """The plane a x + b y = c given at any scale: (a, b, c) / ||(a, b)||.

        Raises:
            ValueError: a coefficient is not finite or (a, b) = 0.
        """
        a, b, c = float(a), float(b), float(c)
        norm = float(np.hypot(a, b))
        if not (np.isfinite(norm) and np.isfinite(c)) or norm < 1e-12:
            raise ValueError(f"plane must be finite (a, b, c) with (a, b) != 0, got {(a, b, c)}")
        return cls((a / norm, b / norm), c / norm)

    @classmethod
    def from_angle(cls, theta: float, offset: float) -> "RetractionPlane":
        """Plane with normal (cos theta, sin theta) and offset c."""
        return cls((float(np.cos(theta)), float(np.sin(theta))), offset)

    @property
    def angle(self) -> float:
        """theta = atan2(b, a) in (-pi, pi]."""
        return float(np.arctan2(self.normal[1], self.normal[0]))

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """a x + b y - c for points (n, 2) or (n, 3) in metres (z ignored); >= 0 on the lifted side."""
        pts = np.asarray(points, dtype=np.float64)
        return pts[..., 0] * self.normal[0] + pts[..., 1] * self.normal[1] - self.offset

    def lifted(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool, True on the lifted side."""
        return self.signed_distance(points) >= 0.0

    def hinge_point(self) -> np.ndarray:
        """(3,) the point of the hinge line closest to the origin, c (a, b, 0)."""
        return np.array([self.normal[0] * self.offset, self.normal[1] * self.offset, 0.0])

    def hinge_direction(self) -> np.ndarray:
        """(3,) unit direction of the hinge line, (-b, a, 0)."""
        return np.array([-self.normal[1], self.normal[0], 0.0])

    def as_tuple(self) -> tuple[float, float, float]:
        """(a, b, c)."""
        return (self.normal[0], self.normal[1], self.offset)


@dataclass(frozen=True)
class RetractionPlan:
    """Result of :func:`plan_retraction`.

    Attributes:
        plane: the chosen plane.
        cost: sum of p(y=1) over the lifted query points.
        lifted_mask: (N,) bool, the lifted query points Q_0.
        q_star_index: index of the acquisition point the plane exposes.
    """

    plane: RetractionPlane
    cost: float
    lifted_mask: np.ndarray
    q_star_index: int


def _check_inputs(query_points: np.ndarray, p_attached: np.ndarray, q_star_index: int) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(query_points, dtype=np.float64)
    p = np.asarray(p_attached, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] not in (2, 3) or q.shape[0] == 0:
        raise ValueError(f"query_points must have shape (N, 2) or (N, 3), got {q.shape}")
    if p.shape != (q.shape[0],):
        raise ValueError(f"p_attached must have shape ({q.shape[0]},), got {p.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(p))):
        raise ValueError("query_points and p_attached must be finite")
    if not (0 <= int(q_star_index) < q.shape[0]):
        raise ValueError(f"q_star_index must be in [0, {q.shape[0]}), got {q_star_index}")
    return q[:, :2], p


PLANE_FAMILIES = ("centre", "free")


def _check_family(family: str, centre: np.ndarray | None, query_points: np.ndarray) -> np.ndarray | None:
    if family not in PLANE_FAMILIES:
        raise ValueError(f"plane family must be one of {PLANE_FAMILIES}, got {family!r}")
    if family == "free":
        return None
    if centre is None:
        return query_points.mean(axis=0)
    c = np.asarray(centre, dtype=np.float64).reshape(-1)[:2]
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ValueError(f"centre must be a finite (x, y), got {centre!r}")
    return c


def centre_plane_angles(direction: np.ndarray, n_samples: int, rng: np.random.Generator, clearance_m: float) -> np.ndarray:
    """Normal angles theta uniform on the arc where n(theta) . d >= clearance (module docstring).

    Args:
        direction: d = q* - x_c, (2,) metres.
        n_samples: number of angles; rng: the generator; clearance_m: the clearance.

    Returns:
        (n_samples,) angles in radians.
    """
    distance = float(np.hypot(direction[0], direction[1]))
    phi = float(np.arctan2(direction[1], direction[0]))
    if distance == 0.0:
        half_width = np.pi
    elif distance <= clearance_m:
        half_width = np.pi / 2
    else:
        half_width = float(np.arccos(clearance_m / distance))
    return phi + rng.uniform(-half_width, half_width, n_samples)


def sample_retraction_planes(
    query_points: np.ndarray,
    q_star_index: int,
    n_samples: int,
    rng: np.random.Generator,
    clearance_m: float = 0.005,
    family: str = "centre",
    centre: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw candidate planes of ``family`` that lift q* with ``clearance_m`` to spare (module docstring).

    Args:
        query_points: (N, 2|3) metres; q_star_index: the acquisition point; n_samples: how many.
        rng: the generator; clearance_m: the clearance.
        family: "centre" (through ``centre``, the tissue centre (x, y); default: the centroid of
            ``query_points``) or "free".

    Returns:
        normals: (n_samples, 2) unit vectors; offsets: (n_samples,) metres.
    """
    q = np.asarray(query_points, dtype=np.float64)[:, :2]
    c = _check_family(family, centre, q)
    if c is not None:
        theta = centre_plane_angles(q[q_star_index] - c, n_samples, rng, clearance_m)
        normals = np.stack([np.cos(theta), np.sin(theta)], axis=1)
        return normals, normals @ c
    theta = rng.uniform(0.0, 2.0 * np.pi, n_samples)
    normals = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    projections = normals @ q.T  # (S, N)
    upper = projections[:, q_star_index] - clearance_m
    lower = np.minimum(projections.min(axis=1) - clearance_m, upper)
    offsets = lower + rng.uniform(0.0, 1.0, n_samples) * (upper - lower)
    return normals, offsets


def plan_retraction(
    query_points: np.ndarray,
    p_attached: np.ndarray,
    q_star_index: int,
    n_samples: int = 2000,
    rng: np.random.Generator | None = None,
    clearance_m: float = 0.005,
    family: str = "centre",
    centre: np.ndarray | None = None,
) -> RetractionPlan:
    """Solve the paper's plane problem by random sampling: the sampled plane of least lifted p(y=1).

    Args:
        query_points: (N, 2|3) float64, metres, scene frame.
        p_attached: (N,) posterior p(y=1 | q) (mu_f).
        q_star_index: index of the acquisition point q* (must end up lifted).
        n_samples: number of candidate planes.
        rng: random generator (default ``np.random.default_rng(0)``).
        clearance_m: minimum signed distance of q* inside the lifted side (relaxed for "centre" planes
            when q* is closer than that to the centre, see the module docstring).
        family: "centre" (the paper's planes through ``centre``) or "free" (offset optimised too).
        centre: the tissue centre (x, y), metres, for "centre" (default: the centroid of the query points;
            pass the centroid of the points under the tissue when the grid has a margin that is not
            symmetric).

    Returns:
        A :class:`RetractionPlan`; ties go to the first sampled minimum.
    """
    q, p = _check_inputs(query_points, p_attached, q_star_index)
    if n_samples < 1:
        raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    rng = np.random.default_rng(0) if rng is None else rng
    normals, offsets = sample_retraction_planes(q, int(q_star_index), n_samples, rng, clearance_m, family, centre)
    lifted = (normals @ q.T) >= offsets[:, None]
    costs = lifted.astype(np.float64) @ p
    best = int(np.argmin(costs))
    plane = RetractionPlane((float(normals[best, 0]), float(normals[best, 1])), float(offsets[best]))
    mask = plane.lifted(q)
    return RetractionPlan(plane, float(p[mask].sum()), mask, int(q_star_index))


def retraction_cost(query_points: np.ndarray, p_attached: np.ndarray, plane: RetractionPlane) -> float:
    """sum of p(y=1) over the query points the plane lifts (the planner's objective for any plane)."""
    return float(np.asarray(p_attached, dtype=np.float64)[plane.lifted(query_points)].sum())


def goal_shape(points: np.ndarray, plane: RetractionPlane, angle: float = np.pi / 2) -> np.ndarray:
    """The paper's goal shape: lifted-side points rotated up by ``angle`` about the hinge line on S.

    In coordinates (d, z), d = a x + b y - c, a point with d >= 0 maps to
    (d cos(angle) - z sin(angle), d sin(angle) + z cos(angle)); its coordinate along the hinge is kept.

    Args:
        points: (n, 3) float64, metres, scene frame (rest shape).
        plane: the retraction plane.
        angle: rotation in radians (pi/2 in the paper).

    Returns:
        (n, 3) float64 goal positions; points with d < 0 are unchanged.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {pts.shape}")
    normal = np.array([plane.normal[0], plane.normal[1], 0.0])
    d = plane.signed_distance(pts)
    z = pts[:, 2]
    lifted = d >= 0.0
    cos_a, sin_a = np.cos(angle), np.sin(angle)
    new_d = d * cos_a - z * sin_a
    new_z = d * sin_a + z * cos_a
    out = pts.copy()
    out[lifted] += (new_d - d)[lifted, None] * normal + (new_z - z)[lifted, None] * np.array([0.0, 0.0, 1.0])
    return out
