"""PSM kinematics straight from the DH table in numpy (no torch): the emulator's own arm model.

The emulated arm must start in well under a second and solve IK at 100 Hz, as a real dVRK controller
does with its own kinematics; importing torch would take seconds. Same chain as the generated URDF
(``tests/robot/test_robot_model.py`` checks both against an independent DH implementation).
"""

from __future__ import annotations

import numpy as np

from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM, JointLimits, SerialKinematics
from bro_console.robot.psm_model import JOINT_NAMES, PSM_DH_JOINTS, TOOL_TIP_ROTATION, dh_origin


class DhKinematics(SerialKinematics):
    """The generated PSM chain (modified DH) placed at ``scene_from_base`` in the scene frame."""

    def __init__(self, scene_from_base: np.ndarray = DEFAULT_SCENE_FROM_RCM) -> None:
        lower = np.array([j.lower for j in PSM_DH_JOINTS])
        upper = np.array([j.upper for j in PSM_DH_JOINTS])
        super().__init__(JointLimits(JOINT_NAMES, lower, upper), scene_from_base)
        self._origins = [dh_origin(j) for j in PSM_DH_JOINTS]
        self._prismatic = [j.joint_type == "prismatic" for j in PSM_DH_JOINTS]
        self._tip = np.eye(4)
        self._tip[:3, :3] = TOOL_TIP_ROTATION

    def _frames(self, q: np.ndarray) -> list[np.ndarray]:
        """Scene-frame pose of every joint frame (after its motion), then the tool tip."""
        frames, transform = [], self.scene_from_base
        for origin, prismatic, qi in zip(self._origins, self._prismatic, q):
            motion = np.eye(4)
            if prismatic:
                motion[2, 3] = qi
            else:
                c, s = np.cos(qi), np.sin(qi)
                motion[:2, :2] = [[c, -s], [s, c]]
            transform = transform @ origin @ motion
            frames.append(transform)
        frames.append(transform @ self._tip)
        return frames

    def forward_batch(self, q: np.ndarray) -> np.ndarray:
        return np.stack([self._frames(qi)[-1] for qi in self._validate_batch(q)])

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # joint i moves along / about the z axis of its own frame, through that frame's origin
        frames = self._frames(self.limits.validate(q))
        tip = frames[-1]
        jac = np.zeros((6, self.dof))
        for i, (frame, prismatic) in enumerate(zip(frames[:-1], self._prismatic)):
            axis = frame[:3, 2]
            if prismatic:
                jac[:3, i] = axis
            else:
                jac[:3, i] = np.cross(axis, tip[:3, 3] - frame[:3, 3])
                jac[3:, i] = axis
        return jac, tip
