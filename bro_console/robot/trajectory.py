"""A retraction turned into tool-tip waypoints: approach, grasp, carry along the goal-shape arc, hold.

The goal shape (SPEC section 5) rotates the lifted side of the tissue by ``angle`` about the retraction
plane's hinge line on the surface. The grasped point therefore travels on a circular arc about that
line; sampling ``goal_shape`` at angles ``angle k / K`` (k = 0..K) gives the carry waypoints, so the
robot servos the grasped point exactly onto its goal-shape position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.core.retraction import RetractionPlane, goal_shape
from bro_console.robot.ik import SerialKinematics
from bro_console.robot.psm_model import JAW_LIMITS_RAD

JAW_OPEN_RAD = float(np.deg2rad(60.0))
JAW_CLOSED_RAD = float(np.deg2rad(-20.0))
"""Jaw angles for open and closed (dVRK close = move_jp to -20 deg, squeezing the tissue)."""


@dataclass(frozen=True)
class RetractionTrajectory:
    """Tool-tip waypoints of one retraction, scene frame.

    The driver visits waypoint i (moving in a straight line from i-1), then sets the jaw to
    ``jaw_rad[i]``; after the last one it holds.

    Attributes:
        grasp_point: (3,) float64, metres: the tissue point that is grasped.
        positions: (n, 3) float64, metres: tool-tip positions.
        rotations: (n, 3, 3) float64: tool-tip orientations (tool frame -> scene frame).
        jaw_rad: (n,) float64: jaw angle commanded after reaching each waypoint, rad.
        grasp_index: index of the waypoint at the grasp point where the jaw closes.
        plane: the retraction plane whose goal shape the carry follows.
        angle_rad: the goal shape's lift angle.
    """

    grasp_point: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray
    jaw_rad: np.ndarray
    grasp_index: int
    plane: RetractionPlane
    angle_rad: float

    def __post_init__(self) -> None:
        n = len(self.positions)
        if self.positions.shape != (n, 3) or n == 0:
            raise ValueError(f"positions must have shape (n, 3) with n >= 1, got {self.positions.shape}")
        if self.rotations.shape != (n, 3, 3):
            raise ValueError(f"rotations must have shape ({n}, 3, 3), got {self.rotations.shape}")
        if self.jaw_rad.shape != (n,):
            raise ValueError(f"jaw_rad must have shape ({n},), got {self.jaw_rad.shape}")
        if self.grasp_point.shape != (3,):
            raise ValueError(f"grasp_point must have shape (3,), got {self.grasp_point.shape}")
        if not 0 <= self.grasp_index < n:
            raise ValueError(f"grasp_index must be in [0, {n}), got {self.grasp_index}")
        for name in ("grasp_point", "positions", "rotations", "jaw_rad"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be finite")
        if np.any(self.jaw_rad < JAW_LIMITS_RAD[0]) or np.any(self.jaw_rad > JAW_LIMITS_RAD[1]):
            raise ValueError(f"jaw_rad must lie in [{JAW_LIMITS_RAD[0]:.4f}, {JAW_LIMITS_RAD[1]:.4f}] rad")

    @property
    def carry_positions(self) -> np.ndarray:
        """(k, 3) waypoints from the grasp to the held end, metres, scene frame."""
        return self.positions[self.grasp_index:]

    def poses(self) -> np.ndarray:
        """(n, 4, 4) tool-tip poses, scene frame."""
        poses = np.tile(np.eye(4), (len(self.positions), 1, 1))
        poses[:, :3, :3] = self.rotations
        poses[:, :3, 3] = self.positions
        return poses


def default_grasp_point(points: np.ndarray, plane: RetractionPlane, *, edge_band_m: float = 0.005) -> np.ndarray:
    """A grasp point for a retraction: the top of the lifted side's far edge.

    Among lifted points whose distance from the hinge line is within ``edge_band_m`` of the largest,
    the highest one; grasping far from the hinge gives the most leverage to lift the flap.

    Args:
        points: (n, 3) float64, metres, scene frame: the tissue's (query or observed) points.
        plane: the retraction plane.

    Returns:
        (3,) float64, metres, scene frame.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must have shape (n, 3) with n >= 1, got {points.shape}")
    lifted = plane.lifted(points)
    if not np.any(lifted):
        raise ValueError("plane lifts none of the points")
    candidates = points[lifted]
    distance = plane.signed_distance(candidates)
    edge = candidates[distance >= distance.max() - edge_band_m]
    return edge[int(np.argmax(edge[:, 2]))].copy()


def plan_retraction_trajectory(grasp_point: np.ndarray, plane: RetractionPlane, kinematics: SerialKinematics, *,
                               angle_rad: float = np.pi / 2, n_carry_waypoints: int = 12,
                               approach_height_m: float = 0.02, jaw_open_rad: float = JAW_OPEN_RAD,
                               jaw_closed_rad: float = JAW_CLOSED_RAD) -> RetractionTrajectory:
    """Waypoints that grasp ``grasp_point`` and carry it along the goal-shape arc of ``plane``.

    Sequence: approach ``approach_height_m`` above the grasp point (jaw open), descend to it, close
    the jaw, then ``n_carry_waypoints`` points ``goal_shape(grasp, plane, angle_rad k / K)``, k = 1..K.
    Orientations are the wrist-straight tool poses of ``kinematics`` (the approach axis along the shaft
    through the RCM), which are reachable wherever the positions are.

    Args:
        grasp_point: (3,) float64, metres, scene frame; must be on the lifted side of ``plane``.
        plane: the retraction plane.
        kinematics: the arm's kinematics (placement in the scene, limits).

    Raises:
        ValueError: bad arguments, or a waypoint the arm cannot reach (the message names it).
    """
    grasp = np.asarray(grasp_point, dtype=np.float64)
    if grasp.shape != (3,) or not np.all(np.isfinite(grasp)):
        raise ValueError(f"grasp_point must be a finite (3,) vector, got shape {grasp.shape}")
    if plane.signed_distance(grasp[None])[0] < 0.0:
        raise ValueError("grasp_point must lie on the lifted side of the plane")
    if n_carry_waypoints < 1:
        raise ValueError(f"n_carry_waypoints must be >= 1, got {n_carry_waypoints}")
    if approach_height_m < 0.0:
        raise ValueError(f"approach_height_m must be >= 0, got {approach_height_m}")
    angles = angle_rad * np.arange(1, n_carry_waypoints + 1) / n_carry_waypoints
    carry = np.stack([goal_shape(grasp[None], plane, angle=float(a))[0] for a in angles])
    positions = np.vstack([grasp + [0.0, 0.0, approach_height_m], grasp, grasp, carry])
    jaw = np.array([jaw_open_rad, jaw_open_rad, jaw_closed_rad] + [jaw_closed_rad] * n_carry_waypoints)
    rotations = np.empty((len(positions), 3, 3))
    for i, position in enumerate(positions):
        try:
            rotations[i] = kinematics.wrist_straight_pose(position)[:3, :3]
        except ValueError as error:
            raise ValueError(f"waypoint {i} at {np.round(position, 4).tolist()} m is unreachable: {error}") from None
    return RetractionTrajectory(grasp, positions, rotations, jaw, 2, plane, float(angle_rad))
