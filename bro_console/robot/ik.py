"""Joint limits and damped-least-squares inverse kinematics shared by every PSM kinematics model.

Frames: a model's base frame is the root of its chain; for the generated PSM that is the remote centre
of motion (RCM). ``scene_from_base`` places it in the scene frame (resection surface z = 0, tissue around
the origin), see :data:`DEFAULT_SCENE_FROM_RCM`. Every pose here is a (4, 4) float64 homogeneous
transform, metres, tool-tip frame -> scene frame, unless a name says ``base``.

Inverse kinematics is damped least squares on the chain Jacobian J (6 x n, linear rows first):
dq = J^T (J J^T + lambda^2 I)^-1 e with e = (p* - p, log(R* R^T)) weighted, projected onto the joint
limits after every step, restarted from a few seeded configurations if it stalls. Subclasses provide
``forward_batch`` and ``jacobian`` (pytorch-kinematics on a URDF in :mod:`bro_console.robot.kinematics`,
plain numpy on the DH table in :mod:`bro_console.robot.dh_kinematics`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from bro_console.robot.psm_model import PSM_DH_JOINTS

# With the wrist straight (q4 = q5 = q6 = 0) the tip lies on the shaft line at distance q3 + this from the
# RCM: d3 offset + d4 + a6 of the DH table.
_TIP_REACH_OFFSET_M = PSM_DH_JOINTS[2].d_offset + PSM_DH_JOINTS[3].d_offset + PSM_DH_JOINTS[5].a


def _rcm_pose() -> np.ndarray:
    # RCM 18 cm above the surface and 4 cm to the -x side of the tissue centre, its frame rotated -20 deg
    # about the scene y axis so that the zero-joint shaft (-z of the RCM frame) points at the middle of
    # the workspace. Found by a grid search over RCM positions and tilts: the tip is at most 0.2335 m from
    # the RCM (insertion <= 0.24 m) and the outer pitch is +-53 deg, so no RCM above the tissue reaches
    # the full 20 x 20 x 12 cm box. This one reaches 97 % of an 11 x 11 x 7 grid of it (it misses the
    # top points, z = 0.12, at |y| >= 0.08 and the bottom points at x = 0.1, |y| >= 0.06) and all of a
    # 15 x 15 cm footprint, z 0..0.12 (tests/robot/test_robot_kinematics.py checks both).
    angle = np.deg2rad(-20.0)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]]
    pose[:3, 3] = [-0.04, 0.0, 0.18]
    return pose


DEFAULT_SCENE_FROM_RCM = _rcm_pose()
"""(4, 4) pose of the generated model's RCM frame in the scene frame."""
WORKSPACE_LOWER_M = np.array([-0.1, -0.1, 0.0])
WORKSPACE_UPPER_M = np.array([0.1, 0.1, 0.12])
"""Tissue workspace box in the scene frame (metres) the default placement reaches."""
TISSUE_FOOTPRINT_HALF_WIDTH_M = 0.075
"""Half width (x and y) of the footprint reached everywhere with margin, z in the workspace range."""


class JointLimitError(ValueError):
    """A joint vector lies outside the joint limits."""


@dataclass(frozen=True)
class LimitCheck:
    """Result of :meth:`JointLimits.clamp`.

    Attributes:
        q: (n,) float64 joint vector clamped into the limits.
        violated: (n,) bool, True where the input was outside its limits.
        violations: one human-readable line per violated joint (name, value, range).
    """

    q: np.ndarray
    violated: np.ndarray
    violations: tuple[str, ...]


@dataclass(frozen=True)
class JointLimits:
    """Joint limits of a chain, in its joint order (rad, m for prismatic joints)."""

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray

    def clamp(self, q: np.ndarray) -> LimitCheck:
        """Clamp ``q`` ((n,) float) into the limits and report which joints were out of range."""
        q = self.validate(q)
        clamped = np.clip(q, self.lower, self.upper)
        violated = clamped != q
        lines = tuple(
            f"{self.names[i]}={q[i]:.6g} outside [{self.lower[i]:.6g}, {self.upper[i]:.6g}]"
            for i in np.flatnonzero(violated)
        )
        return LimitCheck(clamped, violated, lines)

    def check(self, q: np.ndarray) -> np.ndarray:
        """Return ``q`` as float64 if it is within the limits, else raise :class:`JointLimitError`."""
        result = self.clamp(q)
        if result.violations:
            raise JointLimitError("joint limits exceeded: " + "; ".join(result.violations))
        return result.q

    def validate(self, q: np.ndarray) -> np.ndarray:
        """``q`` as a float64 (n,) array; ValueError if its shape is wrong or it is not finite."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (len(self.names),):
            raise ValueError(f"q must have shape ({len(self.names)},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("q must be finite")
        return q


@dataclass(frozen=True)
class IKResult:
    """Result of :meth:`PsmKinematics.inverse`.

    Attributes:
        q: (n,) float64 joint vector, within the joint limits.
        position_error_m: |p* - p(q)| in metres.
        rotation_error_rad: angle of R* R(q)^T in radians.
        iterations: total damped-least-squares iterations over all restarts.
        converged: both errors below the requested tolerances.
    """

    q: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    converged: bool


def rotation_angle(rotation: np.ndarray) -> float:
    """Rotation angle (rad) of a 3x3 rotation matrix."""
    return float(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)))


def _rotation_log(rotation: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) of a rotation matrix (so(3) logarithm), robust near 0 and pi."""
    angle = rotation_angle(rotation)
    skew = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0],
                     rotation[1, 0] - rotation[0, 1]])
    if angle < 1e-9:
        return 0.5 * skew
    if np.pi - angle < 1e-6:
        axis = np.sqrt(np.clip((np.diag(rotation) + 1.0) / 2.0, 0.0, None))
        k = int(np.argmax(axis))
        axis = np.sign(np.where(np.arange(3) == k, 1.0, rotation[k] + rotation[:, k])) * axis
        return angle * axis / np.linalg.norm(axis)
    return angle / (2.0 * np.sin(angle)) * skew


def validate_pose(pose: np.ndarray, name: str) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{name} must have shape (4, 4), got {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError(f"{name} must be finite")
    if np.abs(pose[:3, :3] @ pose[:3, :3].T - np.eye(3)).max() > 1e-6:
        raise ValueError(f"{name} must have an orthonormal rotation block")
    return pose


class SerialKinematics(ABC):
    """FK / IK of a serial chain placed in the scene; subclasses implement ``forward_batch``, ``jacobian``.

    Args:
        limits: joint limits (names in chain order).
        scene_from_base: (4, 4) pose of the chain's base in the scene frame.
    """

    def __init__(self, limits: JointLimits, scene_from_base: np.ndarray = DEFAULT_SCENE_FROM_RCM) -> None:
        self.limits = limits
        self.joint_names = limits.names
        self.scene_from_base = validate_pose(scene_from_base, "scene_from_base")
        self._base_from_scene = np.linalg.inv(self.scene_from_base)

    @property
    def dof(self) -> int:
        """Number of joints of the chain."""
        return len(self.joint_names)

    def forward(self, q: np.ndarray) -> np.ndarray:
        """Tool-tip pose (4, 4) in the scene frame at joints ``q`` ((n,), not limit-checked)."""
        return self.forward_batch(self.limits.validate(q)[None])[0]

    @abstractmethod
    def forward_batch(self, q: np.ndarray) -> np.ndarray:
        """Tool-tip poses (b, 4, 4), scene frame, at joint vectors ``q`` ((b, n) float64)."""

    def _validate_batch(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise ValueError(f"q must have shape (b, {self.dof}), got {q.shape}")
        return q

    @abstractmethod
    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Geometric Jacobian (6, n) in the scene frame (linear rows first) and the tip pose (4, 4)."""

    def inverse(self, target: np.ndarray, q_init: np.ndarray | None = None, *,
                position_tolerance_m: float = 1e-6, rotation_tolerance_rad: float = 1e-5,
                max_iterations: int = 100, restarts: int = 8, damping: float = 1e-3,
                rotation_weight_m: float = 0.05, seed: int = 0) -> IKResult:
        """Joint vector whose tool-tip pose is ``target`` ((4, 4), scene frame), within the joint limits.

        Args:
            target: desired tool-tip pose, scene frame.
            q_init: (n,) warm start (clamped into the limits); default the middle of the limits.
            position_tolerance_m, rotation_tolerance_rad: convergence thresholds.
            max_iterations: damped-least-squares iterations per start.
            restarts: extra starts tried if a start fails: up to this many with the shaft aimed at the target
                (wrist straight, four rolls), then this many uniformly random within the limits (``seed``).
            damping: lambda of the damped pseudo-inverse.
            rotation_weight_m: metres per radian of rotation error in the weighted error vector.

        Returns:
            The best :class:`IKResult` over the starts (``converged`` False if none met the tolerances).
        """
        target = validate_pose(target, "target")
        rng = np.random.default_rng(seed)
        middle = np.clip((self.limits.lower + self.limits.upper) / 2.0, self.limits.lower, self.limits.upper)
        starts = [middle if q_init is None else self.limits.clamp(q_init).q]
        starts += self._wrist_straight_seeds(target[:3, 3])[:restarts]
        starts += [rng.uniform(self.limits.lower, self.limits.upper) for _ in range(restarts)]
        best: IKResult | None = None
        iterations = 0
        for start in starts:
            result = self._solve_from(target, start, position_tolerance_m, rotation_tolerance_rad,
                                      max_iterations, damping, rotation_weight_m)
            iterations += result.iterations
            if best is None or result.converged or self._cost(result, rotation_weight_m) < self._cost(
                    best, rotation_weight_m):
                best = result
            if best.converged:
                break
        assert best is not None
        return IKResult(best.q, best.position_error_m, best.rotation_error_rad, iterations, best.converged)

    @staticmethod
    def _cost(result: IKResult, rotation_weight_m: float) -> float:
        return result.position_error_m + rotation_weight_m * result.rotation_error_rad

    def _wrist_straight_seeds(self, position: np.ndarray) -> list[np.ndarray]:
        # the shaft through the RCM points at the target; try four rolls of the wrist about it
        try:
            q = self.wrist_straight_joints(position)
        except ValueError:
            return []
        seeds = []
        for roll in (0.0, np.pi / 2, -np.pi / 2, np.pi):
            seed = q.copy()
            seed[3] = roll
            seeds.append(seed)
        return seeds

    def _solve_from(self, target: np.ndarray, q: np.ndarray, position_tolerance_m: float,
                    rotation_tolerance_rad: float, max_iterations: int, damping: float,
                    rotation_weight_m: float) -> IKResult:
        weights = np.array([1.0, 1.0, 1.0] + [rotation_weight_m] * 3)
        q = q.copy()
        for iteration in range(max_iterations + 1):
            jac, pose = self.jacobian(q)
            position_error = target[:3, 3] - pose[:3, 3]
            rotation_error = _rotation_log(target[:3, :3] @ pose[:3, :3].T)
            pos_norm, rot_norm = float(np.linalg.norm(position_error)), float(np.linalg.norm(rotation_error))
            if (pos_norm <= position_tolerance_m and rot_norm <= rotation_tolerance_rad) or \
                    iteration == max_iterations:
                break
            weighted_jac = weights[:, None] * jac
            error = weights * np.concatenate([position_error, rotation_error])
            step = weighted_jac.T @ np.linalg.solve(
                weighted_jac @ weighted_jac.T + damping**2 * np.eye(6), error)
            q = np.clip(q + step, self.limits.lower, self.limits.upper)
        converged = pos_norm <= position_tolerance_m and rot_norm <= rotation_tolerance_rad
        return IKResult(q, pos_norm, rot_norm, iteration, converged)

    def wrist_straight_joints(self, position: np.ndarray) -> np.ndarray:
        """Joints (6,) putting the tool tip at ``position`` ((3,) m, scene frame) with the wrist straight.

        With q4 = q5 = q6 = 0 the tip is at RCM + u (q3 + c), u = (sin q1 cos q2, -sin q2, -cos q1 cos q2)
        in the RCM frame, c = d3 + d4 + a6 of the DH table; so q2 = -asin(u_y), q1 = atan2(u_x, -u_z),
        q3 = |p - RCM| - c. Only valid for the generated PSM model (root link = RCM).

        Raises:
            JointLimitError: the position needs joints outside the limits (unreachable).
        """
        position = np.asarray(position, dtype=np.float64)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            raise ValueError(f"position must be a finite (3,) vector, got shape {position.shape}")
        local = self._base_from_scene[:3, :3] @ position + self._base_from_scene[:3, 3]
        distance = float(np.linalg.norm(local))
        if distance < 1e-9:
            raise JointLimitError("position is at the RCM; the shaft direction is undefined")
        u = local / distance
        q = np.zeros(self.dof)
        q[:3] = np.arctan2(u[0], -u[2]), -np.arcsin(np.clip(u[1], -1.0, 1.0)), distance - _TIP_REACH_OFFSET_M
        return self.limits.check(q)

    def wrist_straight_pose(self, position: np.ndarray) -> np.ndarray:
        """Tool-tip pose (4, 4), scene frame, at ``position`` with the wrist straight (approach = shaft)."""
        pose = self.forward(self.wrist_straight_joints(position))
        pose[:3, 3] = position  # exact; FK agrees to rounding
        return pose

    def to_base(self, pose: np.ndarray) -> np.ndarray:
        """A scene-frame pose (4, 4) expressed in the chain's base frame."""
        return self._base_from_scene @ validate_pose(pose, "pose")

    def to_scene(self, pose: np.ndarray) -> np.ndarray:
        """A base-frame pose (4, 4) expressed in the scene frame."""
        return self.scene_from_base @ validate_pose(pose, "pose")
