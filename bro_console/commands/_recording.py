"""What ``run`` and ``serve`` share about a recording given as ``--recorded``: a folder of depth frames
(with its ``camera.json``) or a bag (ROS 1 ``.bag``, ROS 2 bag folder, ``.mcap``) with
``--camera-calibration`` and its topics. Not a command (the leading underscore)."""

from __future__ import annotations

import argparse
from typing import Any

from bro_console.cli import UsageError, option_error, refuse

BAG_TOPIC_OPTIONS = ("camera_topic", "depth_topic", "info_topic")
"""The topic options of a bag."""


def add_topic_arguments(parser: argparse.ArgumentParser) -> None:
    """``--camera-topic``, ``--depth-topic``, ``--info-topic`` (the RealSense ROS wrapper's by default)."""
    parser.add_argument("--camera-topic", default=None,
                        help="colour image topic of a bag (default /camera/color/image_raw; 'none' for no colour)")
    parser.add_argument("--depth-topic", default=None,
                        help="depth image topic of a bag (default /camera/aligned_depth_to_color/image_raw)")
    parser.add_argument("--info-topic", default=None,
                        help="CameraInfo topic of a bag (default /camera/aligned_depth_to_color/camera_info)")


def is_bag_recording(args: argparse.Namespace) -> bool:
    """True if ``--recorded`` names a bag; UsageError for the options that do not fit what it names."""
    from bro_console.camera.bag_frames import is_bag

    if is_bag(args.recorded):
        if args.camera_calibration is None:
            raise UsageError(f"--recorded {args.recorded}: a bag needs --camera-calibration FILE (the camera pose)")
        return True
    refuse(args, ("camera_calibration", *BAG_TOPIC_OPTIONS),
           "with --recorded DIR (they are for a RealSense or a bag; the folder has camera.json)")
    return False


def open_recording(args: argparse.Namespace) -> Any:
    """The frames of ``--recorded`` (a :class:`~bro_console.camera.recorded.RecordedFrames` or
    :class:`~bro_console.camera.bag_frames.BagFrames`); UsageError naming ``--recorded`` if it is unusable."""
    from bro_console.camera import bag_frames
    from bro_console.camera.calibration import load_camera_to_scene
    from bro_console.camera.recorded import RecordedFrames

    if not bag_frames.is_bag(args.recorded):
        try:
            return RecordedFrames(args.recorded)
        except ValueError as error:
            raise option_error("--recorded", args.recorded, error) from error
    try:
        camera_to_scene = load_camera_to_scene(args.camera_calibration)
    except (ValueError, OSError) as error:
        raise option_error("--camera-calibration", args.camera_calibration, error) from error
    camera_topic = bag_frames.REALSENSE_CAMERA_TOPIC if args.camera_topic is None else args.camera_topic
    try:
        return bag_frames.BagFrames(
            args.recorded, camera_to_scene, camera_topic=None if camera_topic == "none" else camera_topic,
            depth_topic=args.depth_topic or bag_frames.REALSENSE_DEPTH_TOPIC,
            info_topic=args.info_topic or bag_frames.REALSENSE_INFO_TOPIC)
    except ValueError as error:
        raise option_error("--recorded", args.recorded, error) from error


def recording_source(args: argparse.Namespace, frames: Any) -> dict[str, Any]:
    """What a session row records of the recording ``frames`` opened from ``args``."""
    from pathlib import Path

    from bro_console.camera.bag_frames import BagFrames

    source: dict[str, Any] = {"path": str(Path(args.recorded).resolve()), "kind": "folder"}
    if isinstance(frames, BagFrames):
        source.update(kind="bag", topics=dict(frames.topics))
    return source
