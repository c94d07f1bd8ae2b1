"""The PSM's measured state from a bag, one reading per camera frame (CRTK topics, read with ``rosbags``).

A dVRK arm publishes (namespace ``/<arm>/``, see ``shared/facts/dvrk.md``): ``measured_js``
(sensor_msgs/JointState, rad and m), ``jaw/measured_js`` (the jaw angle, rad) and ``measured_cp``
(geometry_msgs/PoseStamped, the tool tip in the arm's CRTK base frame, metres). Each is optional.

Policy: the messages of each topic are taken in header-stamp order, a stamp of 0 (CRTK: invalid data)
dropped; a camera frame gets, of each topic, the last message stamped at or before the frame (none if
the topic has none yet). Nothing is interpolated and the pose stays in the arm's base frame (a bag does
not say where that frame is in the scene).
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bro_console.camera.bag_frames import read_topics
from bro_console.robot.transport import xyz_quat_to_pose


@dataclass(frozen=True, eq=False)
class PsmReading:
    """The arm's last measured state at one camera frame; a field is None where the bag has none yet.

    Attributes:
        joint_names: the ``measured_js`` joint names.
        joints: (n,) float64 ``measured_js`` positions, rad (m for the insertion joint).
        jaw_rad: ``jaw/measured_js`` position 0, rad.
        tool_pose: (4, 4) float64 ``measured_cp``, tool tip in the arm's CRTK base frame, metres.
        stamps_s: header stamp (seconds) of each message used, by topic kind (``js``, ``jaw``, ``cp``).
    """

    joint_names: tuple[str, ...] | None
    joints: np.ndarray | None
    jaw_rad: float | None
    tool_pose: np.ndarray | None
    stamps_s: dict[str, float]

    def to_json(self) -> dict[str, Any]:
        """Plain JSON (what a session row keeps)."""
        return {"joint_names": None if self.joint_names is None else list(self.joint_names),
                "joints": None if self.joints is None else [float(v) for v in self.joints],
                "jaw_rad": self.jaw_rad,
                "tool_pose": None if self.tool_pose is None else self.tool_pose.tolist(),
                "stamps_s": dict(self.stamps_s)}


def psm_topics(arm: str) -> dict[str, str]:
    """The CRTK topics of arm ``arm`` (e.g. ``PSM1``) by kind."""
    base = "/" + arm.strip("/")
    return {"js": f"{base}/measured_js", "jaw": f"{base}/jaw/measured_js", "cp": f"{base}/measured_cp"}


def _value(kind: str, message: Any) -> Any:
    if kind == "cp":
        p, q = message.pose.position, message.pose.orientation
        return xyz_quat_to_pose(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))
    positions = np.asarray(message.position, np.float64)
    return (tuple(message.name), positions) if kind == "js" else (float(positions[0]) if positions.size else None)


def read_psm(path: str | Path, arm: str, frame_stamps_s: Sequence[float]) -> list[PsmReading] | None:
    """One :class:`PsmReading` per frame stamp (see the module docstring), or None if the bag has none of
    the arm's topics.

    Raises:
        RecordingError: the bag cannot be read.
    """
    topics = psm_topics(arm)
    messages = read_topics(Path(path), topics, optional=tuple(topics))
    if not any(messages.values()):
        return None
    series = {kind: sorted((item for item in found if item[0] > 0), key=lambda item: item[0])
              for kind, found in messages.items()}
    stamps = {kind: [stamp for stamp, _ in found] for kind, found in series.items()}
    readings = []
    for frame_stamp in frame_stamps_s:
        latest: dict[str, tuple[float, Any]] = {}
        for kind, found in series.items():
            index = bisect.bisect_right(stamps[kind], frame_stamp) - 1
            if index >= 0:
                latest[kind] = (found[index][0], _value(kind, found[index][1]))
        names, joints = latest["js"][1] if "js" in latest else (None, None)
        readings.append(PsmReading(names, joints, latest["jaw"][1] if "jaw" in latest else None,
                                   latest["cp"][1] if "cp" in latest else None,
                                   {kind: stamp for kind, (stamp, _) in latest.items()}))
    return readings
