"""RecordedFrames / RecordedClouds on real files: PNG and .npy depth, .npy and .ply clouds, bad folders."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from bro_console.camera.frames import depth_to_cloud, look_at
from bro_console.camera.recorded import (
    RecordedClouds,
    RecordedFrames,
    RecordingError,
    RecordingExhaustedError,
)

W, H = 40, 30
TRANSFORM = look_at(np.array([0.0, 0.0, 0.3]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))


def write_camera_json(folder, **overrides):
    content = {"intrinsics": {"width": W, "height": H, "fx": 40.0, "fy": 40.0, "cx": 19.5, "cy": 14.5},
               "camera_to_scene": TRANSFORM.tolist()}
    content.update(overrides)
    (folder / "camera.json").write_text(json.dumps(content))


def depth_folder(tmp_path):
    """Frames 0 (PNG, mm), 1 (.npy, m) and 10 (PNG): the scene plane z=0 0.3 m below, a step to 0.25 m."""
    folder = tmp_path / "rec"
    folder.mkdir()
    write_camera_json(folder)
    depth_mm = np.full((H, W), 300, np.uint16)
    depth_mm[:, W // 2 :] = 250
    Image.fromarray(depth_mm).save(folder / "depth_0000.png")
    np.save(folder / "depth_0001.npy", depth_mm.astype(np.float64) / 1000.0 + 0.001)
    Image.fromarray(depth_mm + 10).save(folder / "depth_0010.png")
    for number in (0, 1, 10):
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[..., 0] = number
        Image.fromarray(rgb).save(folder / f"color_{number:04d}.png")
    return folder


def test_depth_folder_plays_back_in_numeric_order(tmp_path):
    frames = RecordedFrames(depth_folder(tmp_path))
    assert len(frames) == 3
    first, second, third = frames.read(), frames.read(), frames.read()
    with pytest.raises(RecordingExhaustedError):
        frames.read()
    assert [int(f.color[0, 0, 0]) for f in (first, second, third)] == [0, 1, 10]
    assert first.depth_m.dtype == np.float32 and first.depth_m[0, 0] == np.float32(0.3)
    np.testing.assert_allclose(second.depth_m[0, 0], 0.301, rtol=1e-6)
    np.testing.assert_allclose(third.depth_m[0, -1], 0.26, rtol=1e-6)
    points, colors = depth_to_cloud(first)
    assert len(points) == W * H
    left = points[:, 0] < 0  # image left is scene -x for this camera
    np.testing.assert_allclose(points[left, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(points[~left, 2], 0.05, atol=1e-6)
    assert [int(f.color[0, 0, 0]) for f in frames] == [0, 1, 10]  # iteration does not move read()'s cursor
    assert frames[-1].depth_m[0, 0] == np.float32(0.31)


def test_depth_scale_and_missing_colour(tmp_path):
    folder = tmp_path / "rec"
    folder.mkdir()
    write_camera_json(folder, depth_scale_m=1e-4)
    Image.fromarray(np.full((H, W), 2500, np.uint16)).save(folder / "depth_0003.png")
    frame = RecordedFrames(folder)[0]
    assert frame.depth_m[5, 5] == np.float32(2500) * np.float32(1e-4) and not frame.color.any()


@pytest.mark.parametrize(
    ("breakage", "message"),
    [
        (lambda f: (f / "camera.json").unlink(), "no camera.json"),
        (lambda f: (f / "color_0001.png").unlink(), r"unmatched frames \[1\]"),
        (lambda f: write_camera_json(f, camera_to_scene=np.eye(3).tolist()), "malformed"),
        (lambda f: write_camera_json(f, intrinsics={"width": W}), "malformed"),
        (lambda f: np.save(f / "depth_0000.npy", np.zeros((H, W))), "two depth files for frame 0"),
        (lambda f: [p.unlink() for p in f.glob("depth_*")], "no depth_NNNN"),
    ],
)
def test_broken_depth_folders_are_refused_when_opened(tmp_path, breakage, message):
    folder = depth_folder(tmp_path)
    breakage(folder)
    with pytest.raises(RecordingError, match=message):
        RecordedFrames(folder)


def test_corrupt_and_wrong_files_are_named_when_read(tmp_path):
    folder = depth_folder(tmp_path)
    (folder / "depth_0000.png").write_bytes(b"\x89PNG garbage")
    np.save(folder / "depth_0001.npy", np.zeros((H + 1, W)))
    Image.fromarray(np.zeros((H, W), np.uint8)).save(folder / "depth_0010.png")
    frames = RecordedFrames(folder)
    with pytest.raises(RecordingError, match="depth_0000.png is not a readable PNG"):
        frames[0]
    with pytest.raises(RecordingError, match=r"depth_0001.npy has shape \(31, 40\)"):
        frames[1]
    with pytest.raises(RecordingError, match="depth_0010.png must be a 16-bit"):
        frames[2]
    with pytest.raises(RecordingError, match="does not exist"):
        RecordedFrames(tmp_path / "nowhere")


def test_cloud_folder_npy_and_ply_with_calibration(tmp_path):
    import open3d as o3d

    folder = tmp_path / "clouds"
    folder.mkdir()
    rng = np.random.default_rng(0)
    camera_points = rng.uniform(-0.05, 0.05, size=(100, 3)) + [0.0, 0.0, 0.3]
    rgb = rng.integers(0, 256, size=(100, 3))
    np.save(folder / "cloud_0000.npy", np.hstack([camera_points, rgb]))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(camera_points))
    cloud.colors = o3d.utility.Vector3dVector(rgb / 255.0)
    o3d.io.write_point_cloud(str(folder / "cloud_0002.ply"), cloud, write_ascii=False)
    np.save(folder / "cloud_0001.npy", camera_points)
    (folder / "camera_to_scene.json").write_text(json.dumps(TRANSFORM.tolist()))
    clouds = RecordedClouds(folder)
    assert len(clouds) == 3
    expected = camera_points @ TRANSFORM[:3, :3].T + TRANSFORM[:3, 3]
    for index, (points, colors) in enumerate(clouds):
        np.testing.assert_allclose(points, expected, atol=1e-12)
        if index == 1:
            assert colors is None
        else:
            np.testing.assert_array_equal(colors, rgb.astype(np.uint8))


def test_broken_cloud_files(tmp_path):
    folder = tmp_path / "clouds"
    folder.mkdir()
    with pytest.raises(RecordingError, match="no cloud_NNNN"):
        RecordedClouds(folder)
    np.save(folder / "cloud_0000.npy", np.zeros((5, 4)))
    (folder / "cloud_0001.ply").write_text("not a ply")
    np.save(folder / "cloud_0002.npy", np.array([[0.0, np.nan, 0.0]]))
    clouds = RecordedClouds(folder)
    for index, message in enumerate([r"\(n, 3\) or \(n, 6\)", "not a PLY", "non-finite"]):
        with pytest.raises(RecordingError, match=message):
            clouds[index]
    (folder / "camera_to_scene.json").write_text("{}")
    with pytest.raises(ValueError, match="calibration"):
        RecordedClouds(folder)
