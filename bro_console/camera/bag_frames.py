"""Recorded RGB-D frames from a ROS 1 bag, a ROS 2 bag folder or a ROS 2 MCAP file (``rosbags``, no ROS needed).

The topics default to the RealSense ROS wrapper's (``realsense2_camera`` with ``align_depth`` on): colour
``/camera/color/image_raw``, depth aligned to colour ``/camera/aligned_depth_to_color/image_raw`` and its
``sensor_msgs/CameraInfo`` ``/camera/aligned_depth_to_color/camera_info``. The intrinsics come from the
first CameraInfo (K), the depth unit from the image encoding (``16UC1``: millimetres, ``32FC1``: metres;
any other encoding is refused). Colour (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``) must have the depth
image's size, i.e. be aligned to it, or be left out (``camera_topic=None``: black frames).

Frames follow the depth images in time order (header stamps), one frame per depth image; each takes the
colour image with the nearest stamp, which must lie within ``max_skew_s``. The bag carries no camera
pose the loop can trust, so ``camera_to_scene`` is given (a calibration, as in ``camera.json``). The
whole recording is decoded when it is opened, so any problem is reported then; the sizes a bag declares are
checked against the file before it is read (:mod:`bro_console.camera.bag_sizes`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from bro_console.camera.bag_sizes import check_declared_sizes
from bro_console.camera.calibration import check_rigid_transform
from bro_console.camera.frames import CameraIntrinsics, RGBDFrame
from bro_console.camera.recorded import RecordingError, _Recording
from bro_console.untrusted import printable

REALSENSE_CAMERA_TOPIC = "/camera/color/image_raw"
REALSENSE_DEPTH_TOPIC = "/camera/aligned_depth_to_color/image_raw"
REALSENSE_INFO_TOPIC = "/camera/aligned_depth_to_color/camera_info"

_DEPTH_ENCODINGS = {"16UC1": ("u2", 0.001), "32FC1": ("f4", 1.0)}
"""Depth encoding -> (numpy type, metres per unit)."""
_COLOR_ENCODINGS = {"rgb8": (3, (0, 1, 2)), "bgr8": (3, (2, 1, 0)), "rgba8": (4, (0, 1, 2)), "bgra8": (4, (2, 1, 0))}
"""Colour encoding -> (channels, indices of R, G, B)."""


def is_bag(path: str | Path) -> bool:
    """True for what :class:`BagFrames` opens: a ``.bag`` or ``.mcap`` file, or a folder with ``metadata.yaml``."""
    path = Path(path)
    return path.suffix in (".bag", ".mcap") and path.is_file() or (path / "metadata.yaml").is_file()


def _stamp(message: Any) -> float:
    return float(message.header.stamp.sec) + 1e-9 * float(message.header.stamp.nanosec)


def _pixels(message: Any, topic: str, dtype: str, channels: int) -> np.ndarray:
    """(height, width, channels) array of a sensor_msgs/Image, honouring its row step and byte order."""
    item = np.dtype(dtype).newbyteorder(">" if message.is_bigendian else "<")
    row_bytes = message.width * channels * item.itemsize
    data = np.asarray(message.data, dtype=np.uint8)
    if message.step < row_bytes or len(data) < message.step * message.height:
        raise RecordingError(f"{topic}: image data ({len(data)} bytes, step {message.step}) is too short for "
                             f"{message.width}x{message.height} {message.encoding}")
    rows = data[: message.step * message.height].reshape(message.height, message.step)[:, :row_bytes]
    return np.ascontiguousarray(rows).view(item).reshape(message.height, message.width, channels)


def _depth_m(message: Any, topic: str) -> np.ndarray:
    if message.encoding not in _DEPTH_ENCODINGS:
        raise RecordingError(f"{topic}: depth encoding {message.encoding!r} is not one of {sorted(_DEPTH_ENCODINGS)}")
    dtype, scale = _DEPTH_ENCODINGS[message.encoding]
    depth = _pixels(message, topic, dtype, 1)[:, :, 0].astype(np.float32)
    return depth * np.float32(scale) if scale != 1.0 else depth


def _color(message: Any, topic: str) -> np.ndarray:
    if message.encoding not in _COLOR_ENCODINGS:
        raise RecordingError(f"{topic}: colour encoding {message.encoding!r} is not one of {sorted(_COLOR_ENCODINGS)}")
    channels, order = _COLOR_ENCODINGS[message.encoding]
    return np.ascontiguousarray(_pixels(message, topic, "u1", channels)[:, :, list(order)])


def read_topics(path: Path, topics: dict[str, str], optional: tuple[str, ...] = ()) -> dict[str, list[tuple[float, Any]]]:
    """Every message of ``topics`` (kind -> topic) in the bag ``path``, deserialised, as (header stamp, message).

    The kinds in ``optional`` may be absent from the bag or hold no messages (their lists are then empty);
    every other topic must be there with at least one message.

    Raises:
        RecordingError: the bag cannot be read (or is truncated), or a required topic is missing or empty.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    found: dict[str, list[tuple[float, Any]]] = {kind: [] for kind in topics}
    kinds = {topic: kind for kind, topic in topics.items()}
    try:
        check_declared_sizes(path)
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            present = {c.topic for c in reader.connections}
            required = [topic for kind, topic in topics.items() if kind not in optional]
            if missing := sorted(t for t in required if t not in present):
                raise RecordingError(f"{path} has no topic {', '.join(missing)} (topics: {sorted(present)})")
            connections = [c for c in reader.connections if c.topic in kinds]
            for connection, _, raw in reader.messages(connections=connections) if connections else ():  # [] is all
                message = reader.deserialize(raw, connection.msgtype)
                found[kinds[connection.topic]].append((_stamp(message), message))
    except RecordingError:
        raise
    except Exception as error:  # rosbags raises its own error types per format, and struct/EOF errors on truncation
        reason = printable(" ".join(str(error).split()))[:300]  # rosbags' messages may quote the file's text
        raise RecordingError(f"{path} is not a readable bag: {type(error).__name__}: {reason}") from None
    for kind, topic in topics.items():
        if not found[kind] and kind not in optional:
            raise RecordingError(f"{path}: topic {topic} holds no messages")
    return found


class BagFrames(_Recording[RGBDFrame]):
    """The RGB-D frames of a bag; see the module docstring.

    Args:
        path: a ROS 1 ``.bag``, a ROS 2 bag folder, or a ROS 2 ``.mcap`` file.
        camera_to_scene: (4, 4) rigid camera (OpenCV optical frame) -> scene transform.
        camera_topic: colour image topic, or None for no colour.
        depth_topic: depth image topic (aligned to the colour image when there is one).
        info_topic: the depth image's CameraInfo topic.
        max_skew_s: largest accepted stamp difference between a depth image and its colour image.

    Attributes:
        topics: the topics read, by kind (``depth``, ``info``, ``color``).

    Raises:
        RecordingError: unreadable or truncated bag, a missing topic, an unknown encoding, sizes that
            disagree, or a depth image without colour within ``max_skew_s``.
    """

    def __init__(self, path: str | Path, camera_to_scene: np.ndarray, *,
                 camera_topic: str | None = REALSENSE_CAMERA_TOPIC, depth_topic: str = REALSENSE_DEPTH_TOPIC,
                 info_topic: str = REALSENSE_INFO_TOPIC, max_skew_s: float = 0.05) -> None:
        super().__init__()
        self.path = Path(path)
        self.camera_to_scene = check_rigid_transform(camera_to_scene, "camera_to_scene")
        topics = {"depth": depth_topic, "info": info_topic, **({"color": camera_topic} if camera_topic else {})}
        self.topics = topics
        messages = read_topics(self.path, topics)
        info = messages["info"][0][1]
        k = np.asarray(info.k if hasattr(info, "k") else info.K, np.float64)  # ROS 2 names it k, ROS 1 K
        self.intrinsics = CameraIntrinsics(int(info.width), int(info.height), float(k[0]), float(k[4]),
                                           float(k[2]), float(k[5]))
        if self.intrinsics.fx <= 0 or self.intrinsics.fy <= 0 or self.intrinsics.width < 1:
            raise RecordingError(f"{self.path}: {info_topic} has no valid intrinsics (K = {k.tolist()})")
        colors = [(stamp, _color(m, camera_topic)) for stamp, m in messages.get("color", [])] if camera_topic else []
        self._frames = [self._frame(stamp, _depth_m(m, depth_topic), colors, max_skew_s)
                        for stamp, m in sorted(messages["depth"], key=lambda item: item[0])]

    def _frame(self, stamp: float, depth: np.ndarray, colors: list[tuple[float, np.ndarray]],
               max_skew_s: float) -> RGBDFrame:
        shape = (self.intrinsics.height, self.intrinsics.width)
        if depth.shape != shape:
            raise RecordingError(f"{self.path}: depth image at {stamp:.6f} s is {depth.shape}; CameraInfo says {shape}")
        color = np.zeros((*shape, 3), np.uint8)
        if colors:
            skew, color = min(((abs(t - stamp), c) for t, c in colors), key=lambda item: item[0])
            if skew > max_skew_s:
                raise RecordingError(f"{self.path}: no colour image within {max_skew_s} s of the depth image at "
                                     f"{stamp:.6f} s (nearest {skew:.3f} s)")
            if color.shape[:2] != shape:
                raise RecordingError(f"{self.path}: colour images are {color.shape[:2]}, depth {shape}: the colour "
                                     "is not aligned to the depth (record aligned depth, or give no camera topic)")
        return RGBDFrame(depth_m=depth, color=color, intrinsics=self.intrinsics,
                         camera_to_scene=self.camera_to_scene.copy(), timestamp_s=stamp)

    def __len__(self) -> int:
        return len(self._frames)

    def __getitem__(self, index: int) -> RGBDFrame:
        return self._frames[self._check_index(index)]
