"""A stored session as one MCAP file with Foxglove schemas, to open in Foxglove or Lichtblick.

Schemas: the protobuf Foxglove schemas of ``foxglove-schemas-protobuf`` (each channel's schema is the
message's FileDescriptorSet, so any MCAP reader can decode it without this package); the proposals and
the decisions are JSON on channels with a JSON schema (their payloads are free-form JSON). Protobuf was
chosen over the JSON Foxglove schemas because the cloud and the grids carry their arrays as packed bytes:
JSON would need base64 and several times the size.

Channels (all frames are ``scene``, the session's scene frame in metres, unless said otherwise):

- ``/camera/points`` (foxglove.PointCloud): the observed cloud P_t, x/y/z float64 (+ red/green/blue/alpha
  uint8 when the step stored colours).
- ``/sbhm/mean``, ``/sbhm/std``, ``/acquisition`` (foxglove.Grid): mu_f, sqrt(diag Sigma_f) and the
  acquisition function's values over the query grid, one float64 field each (only when the query points
  form a regular grid; the grid lies at the query points' mean height).
- ``/plan/proposal`` (foxglove.SceneUpdate): the next step's q* and retraction plane, this step's incision
  candidates. ``/plan/executed`` (foxglove.SceneUpdate): the q* and plane this step executed, the points cut.
- ``/psm/joint_states`` (foxglove.JointStates): the arm's joints from the step's driver state, if present.
- ``/tf`` (foxglove.FrameTransforms): ``scene`` -> ``camera`` (OpenCV optical frame) and ``scene`` ->
  ``psm_base``, for the poses the caller knows (a session does not store them).
- ``/session/proposals`` (JSON): per step, what it did and proposed (:func:`step_details`), metrics, timings.
- ``/session/decisions`` (JSON): each operator decision, at its own time.

Every step message is logged at the step's ``created_s``; a decision at its ``time_s``.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bro_console.records import OperatorDecision, SessionInfo, StepRecord
from bro_console.store.codec import step_details

def _object_schema(title: str, **properties: str | list[str]) -> dict[str, Any]:
    """A JSON schema of an object with the given property types."""
    return {"title": title, "type": "object", "properties": {name: {"type": kind} for name, kind in properties.items()}}


PROPOSAL_SCHEMA = _object_schema(
    "bro.StepProposal", step="integer", created_s="number", acquisition="string",
    planned_retraction=["object", "null"], executed_retraction=["object", "null"], proposed_incision="array",
    executed_incision=["array", "null"], next_proposal=["object", "null"], metrics="object", timings_s="object")
"""JSON schema of ``/session/proposals`` messages."""

DECISION_SCHEMA = _object_schema("bro.OperatorDecision", step="integer", gate="string", kind="string",
                                 operator="string", payload="object", time_s="number",
                                 sent_s="number")
"""JSON schema of ``/session/decisions`` messages."""

_COLORS = {
    "q_star": (1.0, 0.85, 0.0, 1.0), "plane": (0.1, 0.6, 1.0, 1.0), "incision": (1.0, 0.2, 0.2, 1.0),
    "executed_q_star": (1.0, 0.5, 0.0, 1.0), "executed_plane": (0.0, 0.9, 0.4, 1.0),
    "executed_incision": (0.6, 0.0, 0.0, 1.0),
}
_Q_STAR_DIAMETER_M = 0.004
_INCISION_DIAMETER_M = 0.003
_LINE_THICKNESS_M = 0.001


@dataclass(frozen=True)
class GridLayout:
    """A regular grid over the query points: which query point sits in which cell.

    Attributes:
        origin: (3,) metres, scene frame: the corner of cell (row 0, column 0) (its cell's centre minus
            half a cell), at the query points' mean height.
        cell_size: (dx, dy) metres.
        columns, rows: grid size; columns run along scene x, rows along scene y.
        order: (rows * columns,) int64, the query point index of each cell, row-major.
    """

    origin: np.ndarray
    cell_size: tuple[float, float]
    columns: int
    rows: int
    order: np.ndarray


def _axis(values: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The distinct values (to 1 nm) of one coordinate and their spacing, or None if they are not evenly spaced."""
    distinct = np.unique(np.round(values, 9))
    if len(distinct) == 1:
        return distinct, 0.0
    steps = np.diff(distinct)
    if not np.allclose(steps, steps[0], rtol=1e-6, atol=1e-9):
        return None
    return distinct, float(steps.mean())


def grid_layout(query_points: np.ndarray) -> GridLayout | None:
    """The regular grid the query points form in scene x-y, or None when they form none (missing or extra
    points, uneven spacing, a single point)."""
    xs, ys = _axis(query_points[:, 0]), _axis(query_points[:, 1])
    if xs is None or ys is None or len(xs[0]) * len(ys[0]) != len(query_points):
        return None
    (x_values, dx), (y_values, dy) = xs, ys
    dx, dy = dx or dy, dy or dx
    if dx <= 0.0:
        return None
    columns = np.rint((query_points[:, 0] - x_values[0]) / dx).astype(np.int64)
    rows = np.rint((query_points[:, 1] - y_values[0]) / dy).astype(np.int64)
    cells = rows * len(x_values) + columns
    if len(np.unique(cells)) != len(query_points):
        return None
    order = np.empty(len(query_points), np.int64)
    order[cells] = np.arange(len(query_points))
    height = float(query_points[:, 2].mean()) if query_points.shape[1] == 3 else 0.0
    origin = np.array([x_values[0] - dx / 2, y_values[0] - dy / 2, height])
    return GridLayout(origin, (dx, dy), len(x_values), len(y_values), order)


def _nanoseconds(seconds: float) -> int:
    return int(round(seconds * 1e9))


class _Messages:
    """Builds the Foxglove protobuf messages of one session (imports the schema classes once)."""

    def __init__(self, info: SessionInfo) -> None:
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
        from foxglove_schemas_protobuf.Point3_pb2 import Point3
        from foxglove_schemas_protobuf.Pose_pb2 import Pose
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

        self.Color, self.Field, self.Point3, self.Pose = Color, PackedElementField, Point3, Pose
        self.Quaternion, self.Vector3 = Quaternion, Vector3
        self.query_points = None if info.query_points is None else np.asarray(info.query_points, np.float64)
        self.layout = None if self.query_points is None else grid_layout(self.query_points)

    @staticmethod
    def timestamp(seconds: float) -> Any:
        from google.protobuf.timestamp_pb2 import Timestamp

        stamp = Timestamp()
        stamp.FromNanoseconds(_nanoseconds(seconds))
        return stamp

    def point(self, index: int) -> np.ndarray:
        """Query point ``index`` in 3-D (z = 0 for 2-D query points)."""
        assert self.query_points is not None
        point = self.query_points[index]
        return np.array([point[0], point[1], point[2] if len(point) == 3 else 0.0])

    def pose(self, translation: Sequence[float] | np.ndarray, rotation: np.ndarray | None = None) -> Any:
        x, y, z, w = (0.0, 0.0, 0.0, 1.0) if rotation is None else _quaternion(rotation)
        return self.Pose(position=self.Vector3(x=translation[0], y=translation[1], z=translation[2]),
                         orientation=self.Quaternion(x=x, y=y, z=z, w=w))

    def point_cloud(self, record: StepRecord) -> Any:
        from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

        names = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
        if record.cloud_colors is not None:
            names += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
        packed = np.zeros(len(record.cloud), dtype=np.dtype(names))
        for axis, name in enumerate("xyz"):
            packed[name] = record.cloud[:, axis]
        if record.cloud_colors is not None:
            for channel, name in enumerate(("red", "green", "blue")):
                packed[name] = record.cloud_colors[:, channel]
            packed["alpha"] = 255
        offsets = {name: offset for name, (_, offset, *_) in (packed.dtype.fields or {}).items()}
        fields = [self.Field(name=name, offset=offsets[name],
                             type=self.Field.FLOAT64 if kind == "<f8" else self.Field.UINT8)
                  for name, kind in names]
        return PointCloud(timestamp=self.timestamp(record.created_s), frame_id="scene", pose=self.pose((0, 0, 0)),
                          point_stride=packed.dtype.itemsize, fields=fields, data=packed.tobytes())

    def grid(self, values: np.ndarray, field: str, created_s: float) -> Any:
        """A foxglove.Grid of ``values`` (N,) at the query points; the layout must exist."""
        from foxglove_schemas_protobuf.Grid_pb2 import Grid
        from foxglove_schemas_protobuf.Vector2_pb2 import Vector2

        layout = self.layout
        assert layout is not None
        cells = np.ascontiguousarray(values[layout.order], dtype="<f8")
        return Grid(timestamp=self.timestamp(created_s), frame_id="scene", pose=self.pose(layout.origin),
                    column_count=layout.columns, cell_size=Vector2(x=layout.cell_size[0], y=layout.cell_size[1]),
                    row_stride=8 * layout.columns, cell_stride=8,
                    fields=[self.Field(name=field, offset=0, type=self.Field.FLOAT64)], data=cells.tobytes())

    def _color(self, key: str) -> Any:
        r, g, b, a = _COLORS[key]
        return self.Color(r=r, g=g, b=b, a=a)

    def _spheres(self, indices: Sequence[int], diameter: float, key: str) -> list[Any]:
        from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive

        size = self.Vector3(x=diameter, y=diameter, z=diameter)
        return [SpherePrimitive(pose=self.pose(self.point(int(i))), size=size, color=self._color(key))
                for i in indices]

    def _plane(self, plane: np.ndarray, key: str) -> tuple[Any, Any]:
        """The plane a x + b y = c on the query points' surface: its trace as a line across the query
        points' extent, and an arrow towards the lifted side (a x + b y >= c)."""
        from foxglove_schemas_protobuf.ArrowPrimitive_pb2 import ArrowPrimitive
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive

        assert self.query_points is not None
        normal = plane[:2] / np.linalg.norm(plane[:2])
        offset = plane[2] / np.linalg.norm(plane[:2])
        low, high = self.query_points[:, :2].min(axis=0), self.query_points[:, :2].max(axis=0)
        centre = (low + high) / 2
        on_line = centre + (offset - centre @ normal) * normal
        along = np.array([-normal[1], normal[0]])
        half = float(np.linalg.norm(high - low)) / 2 + 0.005
        height = float(self.query_points[:, 2].mean()) if self.query_points.shape[1] == 3 else 0.0
        ends = [np.append(on_line + sign * half * along, height) for sign in (-1.0, 1.0)]
        line = LinePrimitive(type=LinePrimitive.LINE_STRIP, pose=self.pose((0, 0, 0)), thickness=_LINE_THICKNESS_M,
                             points=[self.Point3(x=p[0], y=p[1], z=p[2]) for p in ends], color=self._color(key))
        yaw = float(np.arctan2(normal[1], normal[0]))
        rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        arrow = ArrowPrimitive(pose=self.pose(np.append(on_line, height), rotation), shaft_length=0.008,
                               shaft_diameter=0.001, head_length=0.003, head_diameter=0.002, color=self._color(key))
        return line, arrow

    def _entity(self, created_s: float, entity_id: str, **primitives: Any) -> Any:
        from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity

        return SceneEntity(timestamp=self.timestamp(created_s), frame_id="scene", id=entity_id, **primitives)

    def scene_update(self, record: StepRecord, executed: bool) -> Any:
        """The proposal (``executed`` False: next q*, next plane, incision candidates) or what the step
        executed (True: q*, plane, points cut) as a SceneUpdate that first deletes the previous step's entities."""
        from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        prefix = "executed_" if executed else ""
        if executed:
            choice = record.executed
            q_star, plane = (None, None) if choice is None else (choice.q_star_index, choice.plane)
            incision: Sequence[int] = [] if record.executed_incision is None else record.executed_incision.tolist()
        else:
            q_star, plane = record.proposal.acquisition_index, record.proposal.plane
            incision = record.proposal.incision_indices.tolist()
        entities = []
        if q_star is not None and plane is not None:
            line, arrow = self._plane(plane, prefix + "plane")
            entities += [
                self._entity(record.created_s, prefix + "q_star",
                             spheres=self._spheres([q_star], _Q_STAR_DIAMETER_M, prefix + "q_star")),
                self._entity(record.created_s, prefix + "plane", lines=[line], arrows=[arrow]),
            ]
        if incision:
            entities.append(self._entity(record.created_s, prefix + "incision",
                                         spheres=self._spheres(incision, _INCISION_DIAMETER_M, prefix + "incision")))
        deletion = SceneEntityDeletion(timestamp=self.timestamp(record.created_s), type=SceneEntityDeletion.ALL)
        return SceneUpdate(deletions=[deletion], entities=entities)

    def joint_states(self, record: StepRecord, names: Sequence[str]) -> Any | None:
        """The step's joints (``driver_state["joints"]``, + ``jaw_rad`` as ``jaw``), or None if it has none."""
        from foxglove_schemas_protobuf.JointState_pb2 import JointState
        from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

        positions = record.driver_state.get("joints")
        if not isinstance(positions, list) or not positions:
            return None
        joint_names = list(names) if len(names) == len(positions) else [f"joint_{i}" for i in range(len(positions))]
        joints = [JointState(name=name, position=float(value)) for name, value in zip(joint_names, positions)]
        if isinstance(record.driver_state.get("jaw_rad"), (int, float)):
            joints.append(JointState(name="jaw", position=float(record.driver_state["jaw_rad"])))
        return JointStates(timestamp=self.timestamp(record.created_s), joints=joints)

    def frame_transforms(self, created_s: float, children: dict[str, np.ndarray]) -> Any:
        """``scene`` -> each child frame, from its (4, 4) pose in the scene frame."""
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

        transforms = []
        for child, pose in children.items():
            x, y, z, w = _quaternion(pose[:3, :3])
            transforms.append(FrameTransform(
                timestamp=self.timestamp(created_s), parent_frame_id="scene", child_frame_id=child,
                translation=self.Vector3(x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
                rotation=self.Quaternion(x=x, y=y, z=z, w=w)))
        return FrameTransforms(transforms=transforms)


def _quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, np.float64)).as_quat()
    return float(x), float(y), float(z), float(w)


def _proposal_json(record: StepRecord) -> dict[str, Any]:
    metrics = record.metrics
    return {"step": record.index, "created_s": record.created_s, "acquisition": record.acquisition,
            **step_details(record),
            "metrics": {"auprc": metrics.auprc, "discs_left": metrics.discs_left,
                        "incision_accuracy": metrics.incision_accuracy,
                        "incision_accuracy_any_disc": metrics.incision_accuracy_any_disc},
            "timings_s": record.timings_s}


def _decision_json(step: int, decision: OperatorDecision) -> dict[str, Any]:
    return {"step": step, **decision.to_json()}


@dataclass(frozen=True)
class McapExport:
    """What :func:`export_mcap` wrote.

    Attributes:
        path: the MCAP file.
        messages: message count per topic.
        omitted: why channels are missing (e.g. ``"/tf camera: the session does not store the camera pose"``).
    """

    path: Path
    messages: dict[str, int]
    omitted: tuple[str, ...]


class _Channels:
    """Registers each topic's schema and channel on first use and counts messages."""

    def __init__(self, writer: Any) -> None:
        self.writer = writer
        self.ids: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def protobuf(self, topic: str, message: Any, log_s: float) -> None:
        from mcap_protobuf.schema import register_schema

        if topic not in self.ids:
            schema_id = register_schema(self.writer, type(message))
            self.ids[topic] = self.writer.register_channel(topic=topic, message_encoding="protobuf", schema_id=schema_id)
        self._add(topic, message.SerializeToString(), log_s)

    def json(self, topic: str, schema: dict[str, Any], value: dict[str, Any], log_s: float) -> None:
        if topic not in self.ids:
            schema_id = self.writer.register_schema(name=schema["title"], encoding="jsonschema",
                                                    data=json.dumps(schema).encode())
            self.ids[topic] = self.writer.register_channel(topic=topic, message_encoding="json", schema_id=schema_id)
        self._add(topic, json.dumps(value, allow_nan=False).encode(), log_s)

    def _add(self, topic: str, data: bytes, log_s: float) -> None:
        stamp = _nanoseconds(log_s)
        self.writer.add_message(channel_id=self.ids[topic], log_time=stamp, publish_time=stamp, data=data,
                                sequence=self.counts.get(topic, 0))
        self.counts[topic] = self.counts.get(topic, 0) + 1


def export_mcap(
    store: Any,
    session_id: int,
    path: str | Path,
    *,
    camera_to_scene: np.ndarray | None = None,
    scene_from_arm_base: np.ndarray | None = None,
    joint_names: Sequence[str] = (),
) -> McapExport:
    """Write session ``session_id`` of ``store`` (a :class:`~bro_console.store.SessionStore`) to the MCAP
    file ``path``; the channels are listed in the module docstring.

    Args:
        store: the session store.
        session_id: the session.
        path: the output file; FileExistsError (nothing written) if it exists. It is written as a
            temporary file beside ``path`` and linked into place only when complete, so a failure part-way
            leaves nothing behind.
        camera_to_scene: (4, 4) camera pose in the scene frame, for ``/tf`` (sessions do not store it).
        scene_from_arm_base: (4, 4) pose of the arm's base (its RCM frame) in the scene frame, for ``/tf``.
        joint_names: names of the ``driver_state["joints"]`` entries (``joint_<i>`` if empty or of
            another length).

    Returns:
        the path, the message count per topic and the channels left out and why.
    """
    from mcap.writer import CompressionType, Writer

    path = Path(path)
    stored = store.session(session_id)
    messages = _Messages(stored.info)
    frames = {name: np.asarray(pose, np.float64) for name, pose in
              (("camera", camera_to_scene), ("psm_base", scene_from_arm_base)) if pose is not None}
    omitted = [f"/tf {name}: its pose is not stored in the session and was not given"
               for name, pose in (("camera", camera_to_scene), ("psm_base", scene_from_arm_base)) if pose is None]
    if messages.query_points is None:
        omitted.append("/sbhm/*, /acquisition, /plan/*: the session has no query points")
    elif messages.layout is None:
        omitted.append("/sbhm/*, /acquisition: the query points do not form a regular grid")
    if path.exists() or path.is_symlink():
        raise FileExistsError(f"{path} exists")
    descriptor, partial_name = tempfile.mkstemp(prefix=f".{path.name}.partial-", dir=path.parent)
    partial = Path(partial_name)
    try:
        with os.fdopen(descriptor, "wb") as stream:
            writer = Writer(stream, compression=CompressionType.ZSTD)
            writer.start(profile="", library="bro-console")
            channels = _Channels(writer)
            for record in store.steps(session_id):
                _write_step(channels, messages, record, frames, joint_names)
            writer.finish()
        os.link(partial, path)  # into place only when complete; FileExistsError if one appeared meanwhile
    finally:
        partial.unlink()
    return McapExport(path, dict(channels.counts), tuple(omitted))


def _write_step(channels: _Channels, messages: _Messages, record: StepRecord, frames: dict[str, np.ndarray],
                joint_names: Sequence[str]) -> None:
    """Every message of one step."""
    t = record.created_s
    if frames:
        channels.protobuf("/tf", messages.frame_transforms(t, frames), t)
    channels.protobuf("/camera/points", messages.point_cloud(record), t)
    if messages.layout is not None:
        std = np.sqrt(np.clip(record.marginal_variances, 0.0, None))
        channels.protobuf("/sbhm/mean", messages.grid(record.mu_f, "mu_f", t), t)
        channels.protobuf("/sbhm/std", messages.grid(std, "std_f", t), t)
        if record.acquisition_values is not None:
            channels.protobuf("/acquisition", messages.grid(record.acquisition_values, "acquisition", t), t)
    if messages.query_points is not None:
        channels.protobuf("/plan/proposal", messages.scene_update(record, executed=False), t)
        channels.protobuf("/plan/executed", messages.scene_update(record, executed=True), t)
    joints = messages.joint_states(record, joint_names)
    if joints is not None:
        channels.protobuf("/psm/joint_states", joints, t)
    channels.json("/session/proposals", PROPOSAL_SCHEMA, _proposal_json(record), t)
    for decision in record.decisions:
        channels.json("/session/decisions", DECISION_SCHEMA, _decision_json(record.index, decision), decision.time_s)
