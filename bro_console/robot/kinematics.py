"""PSM kinematics from a URDF with pytorch-kinematics (the generated model or an official dVRK one).

See :mod:`bro_console.robot.ik` for frames, limits and the inverse kinematics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch

from bro_console.robot.ik import (
    DEFAULT_SCENE_FROM_RCM,
    TISSUE_FOOTPRINT_HALF_WIDTH_M,
    WORKSPACE_LOWER_M,
    WORKSPACE_UPPER_M,
    IKResult,
    JointLimitError,
    JointLimits,
    LimitCheck,
    SerialKinematics,
    rotation_angle,
)
from bro_console.robot.psm_model import ROOT_LINK, TIP_LINK, default_urdf_path

__all__ = ["DEFAULT_SCENE_FROM_RCM", "TISSUE_FOOTPRINT_HALF_WIDTH_M", "WORKSPACE_LOWER_M", "WORKSPACE_UPPER_M",
           "IKResult", "JointLimitError", "JointLimits", "LimitCheck", "PsmKinematics", "rotation_angle"]


class PsmKinematics(SerialKinematics):
    """FK / IK of a serial chain from a URDF (default: the generated PSM), placed in the scene.

    Args:
        urdf_path: URDF file; ``None`` is the generated ``scenes/psm/psm.urdf``. An official dVRK model
            works if the path from ``root_link`` to ``tip_link`` is a plain serial chain.
        tip_link, root_link: end and base links of the chain.
        scene_from_base: (4, 4) pose of ``root_link`` in the scene frame.
    """

    def __init__(self, urdf_path: str | Path | None = None, *, tip_link: str = TIP_LINK,
                 root_link: str = ROOT_LINK, scene_from_base: np.ndarray = DEFAULT_SCENE_FROM_RCM) -> None:
        path = Path(urdf_path) if urdf_path is not None else default_urdf_path()
        if not path.is_file():
            raise ValueError(f"urdf_path does not exist: {path}")
        self.urdf_path = path
        self.chain = pk.build_serial_chain_from_urdf(path.read_bytes(), tip_link, root_link).to(
            dtype=torch.float64)
        names = tuple(self.chain.get_joint_parameter_names())
        if not names:
            raise ValueError(f"no movable joints between {root_link!r} and {tip_link!r} in {path}")
        lower, upper = self.chain.get_joint_limits()
        super().__init__(JointLimits(names, np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)),
                         scene_from_base)

    def forward_batch(self, q: np.ndarray) -> np.ndarray:
        q = self._validate_batch(q)
        with torch.no_grad():
            base = self.chain.forward_kinematics(torch.from_numpy(q)).get_matrix().numpy()
        return self.scene_from_base @ base

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = self.limits.validate(q)
        with torch.no_grad():
            jac, pose = self.chain.jacobian(torch.from_numpy(q)[None], ret_eef_pose=True)
        rotation = self.scene_from_base[:3, :3]
        jac = jac[0].numpy()
        scene_jac = np.concatenate([rotation @ jac[:3], rotation @ jac[3:]])
        return scene_jac, self.scene_from_base @ pose[0].numpy()

