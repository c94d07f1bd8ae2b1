"""RealSenseCamera through librealsense's own software device: synthetic frames in, RGBDFrame out."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from bro_console.camera.frames import depth_to_cloud, look_at  # noqa: E402
from bro_console.camera.realsense import CameraTimeoutError, RealSenseCamera  # noqa: E402

DEPTH_UNITS = 1e-4  # metres per z16 unit (the D405's default)
W, H = 64, 48  # depth image
CW, CH = 96, 72  # colour image (different size: alignment really resamples)


def intrinsics(width, height, f):
    k = rs.intrinsics()
    k.width, k.height, k.fx, k.fy = width, height, f, f
    k.ppx, k.ppy = (width - 1) / 2, (height - 1) / 2
    k.model, k.coeffs = rs.distortion.none, [0.0] * 5
    return k


def video_stream(kind, fmt, bpp, uid, k):
    stream = rs.video_stream()
    stream.type, stream.fmt, stream.bpp, stream.uid, stream.index = kind, fmt, bpp, uid, 0
    stream.width, stream.height, stream.fps, stream.intrinsics = k.width, k.height, 30, k
    return stream


class SyntheticCamera:
    """A software device streaming a flat background at 0.25 m with a square block at 0.20 m, at 30 Hz.

    The colour camera sees the block red and the background grey; both cameras share the optical centre
    and axis (identity extrinsics) and the same field of view, so the block covers the same image fraction.
    """

    def __init__(self, color_format=rs.format.rgb8):
        self.device = rs.software_device()
        self.depth_sensor = self.device.add_sensor("Depth")
        self.color_sensor = self.device.add_sensor("Color")
        self.depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS)
        self.depth_profile = self.depth_sensor.add_video_stream(
            video_stream(rs.stream.depth, rs.format.z16, 2, 1, intrinsics(W, H, 50.0))).as_video_stream_profile()
        self.color_profile = self.color_sensor.add_video_stream(
            video_stream(rs.stream.color, color_format, 3, 2, intrinsics(CW, CH, 75.0))).as_video_stream_profile()
        extrinsics = rs.extrinsics()
        extrinsics.rotation, extrinsics.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        self.depth_profile.register_extrinsics_to(self.color_profile, extrinsics)
        self.depth = np.full((H, W), round(0.25 / DEPTH_UNITS), np.uint16)
        self.depth[H // 4 : 3 * H // 4, W // 4 : 3 * W // 4] = round(0.20 / DEPTH_UNITS)
        rgb = np.full((CH, CW, 3), 128, np.uint8)
        rgb[CH // 4 : 3 * CH // 4, CW // 4 : 3 * CW // 4] = (255, 0, 0)
        self.color = rgb[..., ::-1].copy() if color_format == rs.format.bgr8 else rgb
        self._stop = threading.Event()
        self._thread = None
        self.frame_number = 0

    def _push(self, sensor, profile, pixels, bpp, number):
        frame = rs.software_video_frame()
        frame.pixels, frame.bpp, frame.stride = pixels, bpp, pixels.shape[1] * bpp
        frame.timestamp, frame.domain = number * 1000.0 / 30, rs.timestamp_domain.hardware_clock
        frame.frame_number, frame.profile = number, profile
        if sensor is self.depth_sensor:
            frame.depth_units = DEPTH_UNITS
        sensor.on_video_frame(frame)

    def _run(self):
        while not self._stop.is_set():
            self.frame_number += 1
            self._push(self.depth_sensor, self.depth_profile, self.depth, 2, self.frame_number)
            self._push(self.color_sensor, self.color_profile, self.color, 3, self.frame_number)
            self._stop.wait(1 / 30)

    def start(self):
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


def interior(mask, margin):
    """Pixels of ``mask`` whose neighbours ``margin`` pixels away (4 directions) are in it too."""
    out = mask.copy()
    for axis in (0, 1):
        for shift in (margin, -margin):
            out &= np.roll(mask, shift, axis)
    return out


@pytest.fixture
def calibration(tmp_path):
    path = tmp_path / "calibration.json"
    # camera 0.25 m above the scene origin looking straight down: the background is the plane z = 0
    transform = look_at(np.array([0.0, 0.0, 0.25]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
    path.write_text(json.dumps({"camera_to_scene": transform.tolist()}))
    return path, transform


@pytest.mark.parametrize("color_format", [rs.format.rgb8, rs.format.bgr8])
def test_aligned_frames_become_the_right_scene_cloud(calibration, color_format):
    path, transform = calibration
    synthetic = SyntheticCamera(color_format)
    camera = RealSenseCamera.from_device(synthetic.device, path, timeout_s=5.0)
    synthetic.start()
    try:
        frames = [camera.read() for _ in range(3)]
    finally:
        synthetic.stop()
        camera.close()
    frame = frames[-1]
    assert frames[0].timestamp_s < frames[1].timestamp_s < frames[2].timestamp_s
    # aligned to colour: colour-stream size and intrinsics, read from the stream profile
    k = frame.intrinsics
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (CW, CH, 75.0, 75.0, (CW - 1) / 2, (CH - 1) / 2)
    assert frame.color.shape == (CH, CW, 3) and frame.depth_m.shape == (CH, CW)
    np.testing.assert_array_equal(frame.camera_to_scene, transform)
    valid = frame.depth_m > 0
    assert valid.mean() > 0.9  # alignment leaves at most a few holes at depth edges
    red = np.all(frame.color == (255, 0, 0), axis=-1)
    grey = np.all(frame.color == 128, axis=-1)
    assert red.sum() > 0 and grey.sum() > 0 and (red | grey).all()  # RGB order, whichever the stream format
    # away from the block's edge, aligned depth is the synthetic depth (rs.align lets the odd occluding
    # edge pixel leak a few pixels into the background, hence a fraction rather than every pixel)
    for region, depth_m in ((interior(red, 3), 0.20), (interior(grey, 3), 0.25)):
        assert np.mean(np.abs(frame.depth_m[valid & region] - depth_m) < 1e-6) > 0.99
    points, colors = depth_to_cloud(frame, min_depth_m=0.07, max_depth_m=0.5)
    is_red = np.all(colors == (255, 0, 0), axis=1)
    # background on the scene plane z = 0, the block 5 cm above it, both centred under the camera
    assert np.median(np.abs(points[~is_red, 2])) < 1e-6
    assert abs(np.median(points[is_red, 2]) - 0.05) < 1e-3
    np.testing.assert_allclose(np.median(points[is_red, :2], axis=0), 0.0, atol=2e-3)


def test_read_times_out_when_frames_stop(calibration):
    synthetic = SyntheticCamera()
    camera = RealSenseCamera.from_device(synthetic.device, calibration[0], timeout_s=0.3)
    try:
        with pytest.raises(CameraTimeoutError, match="0.3 s"):
            camera.read()
    finally:
        camera.close()


def test_bad_calibration_and_missing_streams_are_refused(tmp_path):
    bad = tmp_path / "bad.json"
    scaled = np.diag([2.0, 2.0, 2.0, 1.0])
    bad.write_text(json.dumps({"camera_to_scene": scaled.tolist()}))
    synthetic = SyntheticCamera()
    with pytest.raises(ValueError, match="proper rotation"):
        RealSenseCamera.from_device(synthetic.device, bad)
    with pytest.raises(FileNotFoundError):
        RealSenseCamera.from_device(synthetic.device, tmp_path / "none.json")
    with pytest.raises(ValueError, match="no matching stream profile"):
        RealSenseCamera.from_device(synthetic.device, np.eye(4), width=1280)


def test_refused_arguments_leave_the_device_stopped(calibration):
    synthetic = SyntheticCamera()
    with pytest.raises(ValueError, match="timeout_s"):
        RealSenseCamera.from_device(synthetic.device, calibration[0], timeout_s=0)
    camera = RealSenseCamera.from_device(synthetic.device, calibration[0])  # the sensors could be reopened
    camera.close()
    camera.close()


@pytest.mark.slow  # librealsense's pipeline waits 15 s for a device before giving up
def test_open_without_a_connected_camera_says_so(calibration):
    from bro_console.camera.realsense import CameraNotFoundError

    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense is connected; this checks the no-camera error")
    with pytest.raises(CameraNotFoundError, match="serial 123"):
        RealSenseCamera.open(calibration[0], serial="123")
