"""The PSM's link transforms and triangles at a joint state, in the scene frame (rendering, occlusion).

Loads the URDF with yourdfpy (primitives become trimesh meshes; an official model's meshes load the same
way) so the console can draw the arm and the simulated camera can ray-cast it as an occluder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yourdfpy

from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM
from bro_console.robot.psm_model import JAW_JOINT, JOINT_NAMES, default_urdf_path


class ArmMesh:
    """An arm model posed by joint vectors.

    Args:
        urdf_path: URDF file; ``None`` is the generated ``scenes/psm/psm.urdf``.
        scene_from_base: (4, 4) pose of the URDF's root link in the scene frame.
        joint_names: the URDF's names of the six PSM joints, in DH order.
        jaw_joint: the URDF joint driven by half the jaw angle, or ``None`` if the model has none.
    """

    def __init__(self, urdf_path: str | Path | None = None, *,
                 scene_from_base: np.ndarray = DEFAULT_SCENE_FROM_RCM,
                 joint_names: tuple[str, ...] = JOINT_NAMES, jaw_joint: str | None = JAW_JOINT) -> None:
        path = Path(urdf_path) if urdf_path is not None else default_urdf_path()
        if not path.is_file():
            raise ValueError(f"urdf_path does not exist: {path}")
        self.urdf = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=True)
        missing = [n for n in (*joint_names, *([jaw_joint] if jaw_joint else [])) if n not in self.urdf.joint_map]
        if missing:
            raise ValueError(f"joint_names/jaw_joint not in {path}: {missing}")
        self.scene_from_base = np.asarray(scene_from_base, dtype=np.float64)
        if self.scene_from_base.shape != (4, 4):
            raise ValueError(f"scene_from_base must have shape (4, 4), got {self.scene_from_base.shape}")
        self.joint_names = joint_names
        self.jaw_joint = jaw_joint
        self.link_names: tuple[str, ...] = tuple(self.urdf.link_map)

    def configuration(self, q: np.ndarray, jaw_rad: float = 0.0) -> dict[str, float]:
        """yourdfpy/viser joint configuration for joints ``q`` ((6,) rad/m) and a jaw angle (rad)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (len(self.joint_names),) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be a finite ({len(self.joint_names)},) vector, got shape {q.shape}")
        cfg = dict(zip(self.joint_names, map(float, q)))
        if self.jaw_joint is not None:
            cfg[self.jaw_joint] = float(jaw_rad) / 2.0
        return cfg

    def link_transforms(self, q: np.ndarray, jaw_rad: float = 0.0) -> dict[str, np.ndarray]:
        """Pose (4, 4), link frame -> scene frame, of every link at joints ``q`` and jaw angle ``jaw_rad``."""
        self.urdf.update_cfg(self.configuration(q, jaw_rad))
        root = self.urdf.base_link
        return {name: self.scene_from_base @ self.urdf.get_transform(name, root) for name in self.link_names}

    def triangles(self, q: np.ndarray, jaw_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The arm's surface at joints ``q``: vertices (n, 3) float64 m scene frame, faces (m, 3) int64."""
        self.urdf.update_cfg(self.configuration(q, jaw_rad))
        mesh = self.urdf.scene.to_geometry()
        vertices = np.asarray(mesh.vertices, dtype=np.float64) @ self.scene_from_base[:3, :3].T
        return vertices + self.scene_from_base[:3, 3], np.asarray(mesh.faces, dtype=np.int64)
