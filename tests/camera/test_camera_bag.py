"""Bags as recorded camera input: simulated RealSense-style frames written with rosbags' writers (ROS 2
sqlite3 folder, ROS 2 MCAP file, ROS 1 bag) read back as the same RGBDFrames; bad bags give clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bro_console.camera.bag_frames import (
    REALSENSE_CAMERA_TOPIC,
    REALSENSE_DEPTH_TOPIC,
    BagFrames,
    is_bag,
)
from bro_console.camera.recorded import RecordingError

rosbags = pytest.importorskip("rosbags")
from bag_factory import write_bag  # noqa: E402

TINY_SCENE = str(Path(__file__).parents[1] / "loop" / "tiny_box.toml")


@pytest.fixture(scope="module")
def frames():
    """Three simulated frames, the tissue moved between them, 0.1 s apart."""
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection

    sim = SimulatedDissection.sample(load_scene_config(TINY_SCENE), 3)
    out = [sim.observe(timestamp_s=1000.0 + 0.1 * i) for i in range(3)]
    assert out[0].depth_m.max() > 0 and out[0].color.any()
    return out


@pytest.mark.parametrize("kind, depth_encoding, color_encoding", [
    ("ros2", "32FC1", "rgb8"), ("mcap", "16UC1", "bgr8"), ("ros1", "16UC1", "rgb8"),
])
def test_bag_frames_equal_the_written_frames(tmp_path, frames, kind, depth_encoding, color_encoding):
    path = write_bag(tmp_path / ("b.bag" if kind == "ros1" else "b"), frames, kind, depth_encoding, color_encoding)
    assert is_bag(path)
    recording = BagFrames(path, frames[0].camera_to_scene)
    assert len(recording) == len(frames)
    for got, want in zip(recording, frames):
        expected = want.depth_m if depth_encoding == "32FC1" else (
            np.round(want.depth_m * 1000).astype(np.uint16).astype(np.float32) * np.float32(0.001))
        np.testing.assert_array_equal(got.depth_m, expected)
        assert got.depth_m.dtype == np.float32
        np.testing.assert_array_equal(got.color, want.color)
        assert got.intrinsics == want.intrinsics
        np.testing.assert_array_equal(got.camera_to_scene, want.camera_to_scene)
        assert got.timestamp_s == pytest.approx(want.timestamp_s, abs=1e-9)
    assert recording.read().timestamp_s == pytest.approx(frames[0].timestamp_s, abs=1e-9)


def test_bad_bags_give_clear_errors(tmp_path, frames):
    pose = frames[0].camera_to_scene
    no_depth = write_bag(tmp_path / "a", frames, skip=(REALSENSE_DEPTH_TOPIC,))
    with pytest.raises(RecordingError, match=f"no topic {REALSENSE_DEPTH_TOPIC}"):
        BagFrames(no_depth, pose)
    with pytest.raises(RecordingError, match=f"no topic {REALSENSE_CAMERA_TOPIC}"):
        BagFrames(write_bag(tmp_path / "b", frames, skip=(REALSENSE_CAMERA_TOPIC,)), pose)
    assert len(BagFrames(tmp_path / "b", pose, camera_topic=None)) == 3  # colour is optional when not asked for
    with pytest.raises(RecordingError, match="depth encoding 'mono8'"):
        BagFrames(write_bag(tmp_path / "c", frames[:1], depth_encoding="mono8"), pose)
    with pytest.raises(RecordingError, match="colour encoding 'yuv422'"):
        BagFrames(write_bag(tmp_path / "d", frames[:1], color_encoding="yuv422"), pose)

    whole = write_bag(tmp_path / "e.bag", frames, kind="ros1")
    truncated = tmp_path / "t.bag"
    truncated.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    with pytest.raises(RecordingError, match="not a readable bag"):
        BagFrames(truncated, pose)


def test_serve_recorded_takes_a_bag_with_its_calibration_and_topics(tmp_path, frames):
    import json

    from bro_console.cli import UsageError, build_parser
    from bro_console.commands import serve

    bag = write_bag(tmp_path / "b.bag", frames, kind="ros1")
    calibration = tmp_path / "camera_to_scene.json"
    calibration.write_text(json.dumps(frames[0].camera_to_scene.tolist()))
    parser = build_parser()

    def parse(*argv):
        args = parser.parse_args(["serve", "--robot", "dvrk", "--calibration", "arm.json", *argv])
        serve.check_robot_options(args)
        return args

    read = serve.camera_source(parse("--recorded", str(bag), "--camera-calibration", str(calibration),
                               "--depth-topic", REALSENSE_DEPTH_TOPIC), None)  # a bag's pose is its own
    first, second = read(), read()
    np.testing.assert_array_equal(first.color, frames[0].color)
    assert second.timestamp_s == pytest.approx(frames[1].timestamp_s, abs=1e-9)
    with pytest.raises(UsageError, match="needs --camera-calibration"):
        parse("--recorded", str(bag))
    with pytest.raises(UsageError, match="--depth-topic"):
        parse("--recorded", str(tmp_path), "--depth-topic", "/d")  # a folder has no topics
    with pytest.raises(UsageError, match="/nope"):
        serve.camera_source(parse("--recorded", str(bag), "--camera-calibration", str(calibration), "--info-topic", "/nope"),
                      None)
