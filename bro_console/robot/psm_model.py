"""The dVRK Patient Side Manipulator (PSM) as a URDF built from simple primitives along its DH chain.

The kinematic chain is the Classic PSM with a large needle driver, in modified (Craig) Denavit-Hartenberg
form (``shared/facts/dvrk.md``): joint i's frame is reached from frame i-1 by
``RotX(alpha_i) TransX(a_i) RotZ(theta_i) TransZ(d_i)``, with ``theta_i = offset_i + q_i`` for revolute
joints and ``d_i = offset_i + q_i`` for the prismatic insertion. A URDF joint applies a fixed ``origin``
followed by motion about ``axis``; because ``RotZ`` and ``TransZ`` commute, each DH row becomes
``origin = RotX(alpha) TransX(a) RotZ(theta_offset) TransZ(d_offset)`` with ``axis = z`` exactly.

The chain's root link ``rcm`` is the remote centre of motion (the tool shaft always passes through it);
``tool_tip`` is the last DH frame rotated by :data:`TOOL_TIP_ROTATION`. Two jaw fingers hang off the tip
(``jaw_a`` and its mimic ``jaw_b``, each at half the jaw angle) for rendering only.

Regenerate the committed file with ``python -m bro_console.robot.psm_model scenes/psm/psm.urdf``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT_LINK = "rcm"
TIP_LINK = "tool_tip"
JAW_JOINT = "jaw_a"
JAW_LIMITS_RAD = (float(np.deg2rad(-20.0)), float(np.deg2rad(80.0)))
"""Jaw opening angle range (closed beyond contact is negative), radians."""

TOOL_TIP_ROTATION = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
"""Rotation of the tool-tip frame relative to the last DH frame (no translation)."""


@dataclass(frozen=True)
class DHJoint:
    """One row of the modified DH table.

    Attributes:
        name: joint name (dVRK naming).
        joint_type: "revolute" or "prismatic".
        alpha, a: link twist (rad) and length (m).
        theta_offset: constant added to theta (rad); theta = theta_offset + q for revolute joints.
        d_offset: constant added to d (m); d = d_offset + q for the prismatic joint.
        lower, upper: joint limits (rad, or m for the prismatic joint).
    """

    name: str
    joint_type: str
    alpha: float
    a: float
    theta_offset: float
    d_offset: float
    lower: float
    upper: float


def _deg(x: float) -> float:
    return float(np.deg2rad(x))


PSM_DH_JOINTS: tuple[DHJoint, ...] = (
    DHJoint("outer_yaw", "revolute", np.pi / 2, 0.0, np.pi / 2, 0.0, _deg(-91), _deg(91)),
    DHJoint("outer_pitch", "revolute", -np.pi / 2, 0.0, -np.pi / 2, 0.0, _deg(-53), _deg(53)),
    DHJoint("outer_insertion", "prismatic", np.pi / 2, 0.0, 0.0, -0.4318, 0.0, 0.24),
    DHJoint("outer_roll", "revolute", 0.0, 0.0, 0.0, 0.4162, _deg(-260), _deg(260)),
    DHJoint("outer_wrist_pitch", "revolute", -np.pi / 2, 0.0, -np.pi / 2, 0.0, _deg(-80), _deg(80)),
    DHJoint("outer_wrist_yaw", "revolute", -np.pi / 2, 0.0091, -np.pi / 2, 0.0, _deg(-80), _deg(80)),
)
JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in PSM_DH_JOINTS)
LINK_NAMES: tuple[str, ...] = (ROOT_LINK, "yaw_link", "pitch_link", "insertion_link", "roll_link",
                               "wrist_pitch_link", "wrist_yaw_link")


def _rotation_to_rpy(rotation: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a 3x3 rotation."""
    pitch = float(np.arctan2(-rotation[2, 0], np.hypot(rotation[0, 0], rotation[1, 0])))
    if np.hypot(rotation[0, 0], rotation[1, 0]) < 1e-12:  # gimbal lock: put everything into roll
        return float(np.arctan2(-rotation[1, 2], rotation[1, 1])), pitch, 0.0
    roll = float(np.arctan2(rotation[2, 1], rotation[2, 2]))
    yaw = float(np.arctan2(rotation[1, 0], rotation[0, 0]))
    return roll, pitch, yaw


def dh_origin(joint: DHJoint) -> np.ndarray:
    """Fixed part RotX(alpha) TransX(a) RotZ(theta_offset) TransZ(d_offset) of a DH row, (4, 4)."""
    ca, sa = np.cos(joint.alpha), np.sin(joint.alpha)
    ct, st = np.cos(joint.theta_offset), np.sin(joint.theta_offset)
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    rot_z = np.array([[ct, -st, 0.0], [st, ct, 0.0], [0.0, 0.0, 1.0]])
    transform = np.eye(4)
    transform[:3, :3] = rot_x @ rot_z
    transform[:3, 3] = np.array([joint.a, 0.0, 0.0]) + rot_x @ np.array([0.0, 0.0, joint.d_offset])
    return transform


@dataclass(frozen=True)
class Primitive:
    """A visual primitive in its link's frame.

    Attributes:
        kind: "box" (size = x, y, z extents), "cylinder" (size = radius, length along local z) or
            "sphere" (size = radius,).
        size: dimensions in metres.
        xyz, rpy: origin of the primitive in the link frame (m, rad).
    """

    kind: str
    size: tuple[float, ...]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


_SHAFT_RADIUS_M = 0.0042  # 8.4 mm instrument shaft
_SHAFT_LENGTH_M = 0.4162 - 0.006  # ends just short of the wrist
_HALF_PI = float(np.pi / 2)

# Geometry per link, in the link's own DH frame. At q = 0 the shaft runs along -z of the RCM frame;
# the parallelogram and the yaw drive sit on the shaft's far side, above the port (the RCM).
LINK_PRIMITIVES: dict[str, tuple[Primitive, ...]] = {
    ROOT_LINK: (Primitive("sphere", (0.006,)),),
    # yaw axis = z of this frame; the yaw drive sits 25-40 cm along that axis, joined to the parallelogram's
    # pivot by a bar (kept 15 cm or more from the port so it stays clear of the tissue)
    "yaw_link": (
        Primitive("cylinder", (0.03, 0.15), (0.0, 0.0, 0.33)),
        Primitive("box", (0.02, 0.02, 0.18), (0.0, 0.0, 0.21)),
    ),
    # shaft direction = -y of this frame; the parallelogram bars run parallel to it, 8 cm behind
    "pitch_link": (
        Primitive("box", (0.03, 0.42, 0.03), (0.08, 0.31, 0.0)),
        Primitive("box", (0.03, 0.03, 0.30), (0.08, 0.5, 0.15)),
    ),
    # this frame's origin is the tool carriage, 0.4318 - q3 up the shaft; z points down the shaft
    "insertion_link": (
        Primitive("box", (0.05, 0.05, 0.08), (0.0, 0.0, -0.04)),
        Primitive("cylinder", (_SHAFT_RADIUS_M, _SHAFT_LENGTH_M), (0.0, 0.0, _SHAFT_LENGTH_M / 2)),
    ),
    "roll_link": (Primitive("cylinder", (0.0045, 0.006), (0.0, 0.0, -0.003)),),
    "wrist_pitch_link": (Primitive("box", (0.0091, 0.006, 0.006), (0.00455, 0.0, 0.0)),),
    "wrist_yaw_link": (Primitive("cylinder", (0.003, 0.008), (0.0, 0.0, 0.0)),),
}
# jaw fingers: 10 mm long along the tool tip's z (approach axis), opening about its x axis
JAW_FINGER = Primitive("box", (0.003, 0.0015, 0.010), (0.0, 0.0, 0.005))


def _fmt(values: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in values)


def _geometry_xml(p: Primitive) -> str:
    if p.kind == "box":
        return f'<box size="{_fmt(p.size)}"/>'
    if p.kind == "cylinder":
        return f'<cylinder radius="{p.size[0]!r}" length="{p.size[1]!r}"/>'
    if p.kind == "sphere":
        return f'<sphere radius="{p.size[0]!r}"/>'
    raise ValueError(f"primitive kind must be box, cylinder or sphere, got {p.kind!r}")


def _link_xml(name: str, primitives: tuple[Primitive, ...], colour: str) -> str:
    visuals = "".join(
        f'\n    <visual><origin xyz="{_fmt(p.xyz)}" rpy="{_fmt(p.rpy)}"/>'
        f"<geometry>{_geometry_xml(p)}</geometry>"
        f'<material name="{colour}"/></visual>'
        for p in primitives
    )
    return f'  <link name="{name}">{visuals}\n  </link>\n'


def _joint_xml(name: str, kind: str, parent: str, child: str, origin: np.ndarray,
               limits: tuple[float, float] | None = None, mimic: str | None = None) -> str:
    xyz, rpy = origin[:3, 3], _rotation_to_rpy(origin[:3, :3])
    body = (f'    <parent link="{parent}"/><child link="{child}"/>\n'
            f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n')
    if kind != "fixed":
        axis = "1 0 0" if name.startswith("jaw") else "0 0 1"
        body += f'    <axis xyz="{axis}"/>\n'
    if limits is not None:
        body += f'    <limit lower="{limits[0]!r}" upper="{limits[1]!r}" effort="10.0" velocity="1.0"/>\n'
    if mimic is not None:
        body += f'    <mimic joint="{mimic}" multiplier="-1.0" offset="0.0"/>\n'
    return f'  <joint name="{name}" type="{kind}">\n{body}  </joint>\n'


def psm_urdf_text(robot_name: str = "psm") -> str:
    """The PSM URDF (primitives only) as XML text; root link ``rcm``, end link ``tool_tip``."""
    parts = [f'<?xml version="1.0"?>\n<!-- generated by bro_console.robot.psm_model; do not edit -->\n'
             f'<robot name="{robot_name}">\n',
             '  <material name="arm"><color rgba="0.75 0.75 0.78 1.0"/></material>\n',
             '  <material name="tool"><color rgba="0.25 0.25 0.28 1.0"/></material>\n']
    for index, link in enumerate(LINK_NAMES):
        parts.append(_link_xml(link, LINK_PRIMITIVES[link], "arm" if index < 3 else "tool"))
    for parent, child, joint in zip(LINK_NAMES[:-1], LINK_NAMES[1:], PSM_DH_JOINTS):
        parts.append(_joint_xml(joint.name, joint.joint_type, parent, child, dh_origin(joint),
                                (joint.lower, joint.upper)))
    tip = np.eye(4)
    tip[:3, :3] = TOOL_TIP_ROTATION
    parts.append(_link_xml(TIP_LINK, (), "tool"))
    parts.append(_joint_xml("tool_tip_fixed", "fixed", LINK_NAMES[-1], TIP_LINK, tip))
    half_limits = (JAW_LIMITS_RAD[0] / 2, JAW_LIMITS_RAD[1] / 2)
    for finger, mimic in (("jaw_a", None), ("jaw_b", "jaw_a")):
        parts.append(_link_xml(f"{finger}_link", (JAW_FINGER,), "tool"))
        parts.append(_joint_xml(finger, "revolute", TIP_LINK, f"{finger}_link", np.eye(4),
                                (-half_limits[1], -half_limits[0]) if mimic else half_limits, mimic))
    parts.append("</robot>\n")
    return "".join(parts)


def default_urdf_path() -> Path:
    """Path of the committed, generated PSM URDF (``scenes/psm/psm.urdf`` in the repository)."""
    return Path(__file__).resolve().parents[2] / "scenes" / "psm" / "psm.urdf"


def main(argv: list[str] | None = None) -> int:
    """Write the generated URDF to the path given as the only argument."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m bro_console.robot.psm_model OUTPUT.urdf", file=sys.stderr)
        return 2
    Path(args[0]).parent.mkdir(parents=True, exist_ok=True)
    Path(args[0]).write_text(psm_urdf_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
