"""The arm as a front end draws it: one mesh per rigid link in the scene frame, and retraction frames.

The loop side computes these (it owns the arm model), so a front end needs no robot code: a
:class:`MotionPicture` is what a :class:`~bro_console.loop.events.MotionFramed` event carries.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.loop.array_types import Floats, Indices
from bro_console.robot.arm_mesh import ArmMesh
from bro_console.robot.driver import MotionFrame


@dataclass(frozen=True)
class ArmLinkMesh:
    """One rigid link of the robot arm.

    Attributes:
        name: unique link name (used as the scene-node name).
        vertices: (V, 3) float, metres, link frame.
        faces: (F, 3) int triangle indices into ``vertices``.
        link_to_scene: (4, 4) float64 rigid transform, link frame -> scene frame.
    """

    name: str
    vertices: Floats
    faces: Indices
    link_to_scene: Floats

    def __post_init__(self) -> None:
        v, f = np.shape(self.vertices), np.shape(self.faces)
        if len(v) != 2 or v[1] != 3 or not np.all(np.isfinite(self.vertices)):
            raise ValueError(f"arm link {self.name!r} vertices must be a finite (V, 3) array, got shape {v}")
        if len(f) != 2 or f[1] != 3 or (f[0] and (np.min(self.faces) < 0 or np.max(self.faces) >= v[0])):
            raise ValueError(f"arm link {self.name!r} faces must be (F, 3) indices into its {v[0]} vertices")
        if np.shape(self.link_to_scene) != (4, 4):
            raise ValueError(f"link_to_scene of {self.name!r} must have shape (4, 4), got {np.shape(self.link_to_scene)}")


@dataclass(frozen=True, eq=False)
class MotionPicture:
    """One settled load step of a simulated retraction, as drawn.

    Attributes:
        tissue: (V, 3) the tissue's node positions, metres, scene frame.
        arm_links: the arm at this load step, or None where its waypoint is off the arm's model (keep it).
        load_step, load_steps: load step ``load_step`` of ``load_steps`` (1-based).
    """

    tissue: Floats
    arm_links: tuple[ArmLinkMesh, ...] | None
    load_step: int
    load_steps: int


def arm_link_meshes(arm: ArmMesh, joints: Floats, jaw_rad: float) -> tuple[ArmLinkMesh, ...]:
    """The arm's visual meshes at a joint state, one :class:`ArmLinkMesh` per geometry of the URDF scene.

    Args:
        arm: a :class:`bro_console.robot.arm_mesh.ArmMesh`.
        joints: (6,) joint vector, rad / m.  jaw_rad: jaw angle, rad.
    """
    arm.urdf.update_cfg(arm.configuration(joints, jaw_rad))
    scene = arm.urdf.scene
    links = []
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph.get(node)
        mesh = scene.geometry[geometry_name]
        links.append(ArmLinkMesh(name=str(node), vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces),
                                 link_to_scene=arm.scene_from_base @ transform))
    return tuple(links)


def motion_picture(arm: ArmMesh, frame: MotionFrame) -> MotionPicture:
    """A solver's :class:`~bro_console.robot.driver.MotionFrame` as drawn."""
    links = None if frame.arm_joints is None else arm_link_meshes(arm, frame.arm_joints, frame.jaw_rad)
    return MotionPicture(np.asarray(frame.tissue), links, frame.index, frame.count)
