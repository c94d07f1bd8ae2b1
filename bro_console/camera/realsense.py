"""Intel RealSense source (the paper's D405): aligned depth + colour -> :class:`RGBDFrame`.

Frames come from anything with librealsense's ``wait_for_frames(timeout_ms)``: a started ``rs.pipeline``
(:meth:`RealSenseCamera.open`, a connected camera) or the sensors of any ``rs.device`` started into an
``rs.syncer`` (:meth:`RealSenseCamera.from_device`), which includes an ``rs.software_device`` fed with
synthetic frames, so the whole path (stream profiles, syncing, alignment, depth units, intrinsics) runs
without hardware. Depth is aligned to the colour stream by ``rs.align``; the frame's intrinsics are then
the colour stream's, read from its stream profile, and the depth scale is the depth frame's units.
Lens distortion is ignored (the D405's coefficients are near zero); the cloud is made by the shared
:func:`bro_console.camera.frames.depth_to_cloud`.

``pyrealsense2`` is imported inside the functions that need it (it is an optional dependency).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from bro_console.camera.calibration import check_rigid_transform, load_camera_to_scene
from bro_console.camera.frames import CameraIntrinsics, RGBDFrame


class CameraTimeoutError(TimeoutError):
    """No complete depth + colour frameset arrived within the timeout (camera unplugged or stalled)."""


class CameraNotFoundError(RuntimeError):
    """No connected RealSense matches (or it cannot stream the requested profiles)."""


class FrameSource(Protocol):
    """What :class:`RealSenseCamera` reads from: ``rs.pipeline`` and ``rs.syncer`` both qualify."""

    def wait_for_frames(self, timeout_ms: int) -> Any: ...


def _color_rgb(frame: Any) -> np.ndarray:
    import pyrealsense2 as rs

    image = np.asanyarray(frame.get_data())
    fmt = frame.profile.format()
    if fmt == rs.format.rgb8:
        return image.copy()
    if fmt == rs.format.bgr8:
        return image[..., ::-1].copy()
    if fmt == rs.format.rgba8:
        return image[..., :3].copy()
    if fmt == rs.format.bgra8:
        return image[..., 2::-1].copy()
    raise ValueError(f"colour stream format {fmt} is not supported (use rgb8, bgr8, rgba8 or bgra8)")


def _camera_to_scene(camera_to_scene: np.ndarray | str | Path) -> np.ndarray:
    if isinstance(camera_to_scene, (str, Path)):
        return load_camera_to_scene(camera_to_scene)
    return check_rigid_transform(camera_to_scene)


class RealSenseCamera:
    """A RealSense depth camera with a fixed extrinsic calibration.

    Args:
        frames: a started ``rs.pipeline``, or an ``rs.syncer`` the sensors stream into.
        camera_to_scene: (4, 4) rigid camera -> scene transform, or the path of a calibration file
            (see :mod:`bro_console.camera.calibration`).
        align_to_color: resample depth into the colour image (True), or use both as they come (then
            they must have the same size).
        timeout_s: how long :meth:`read` waits for a complete frameset.
        stop: called by :meth:`close` (stops the pipeline or the sensors).
    """

    def __init__(
        self,
        frames: FrameSource,
        camera_to_scene: np.ndarray | str | Path,
        *,
        align_to_color: bool = True,
        timeout_s: float = 5.0,
        stop: Any = None,
    ) -> None:
        import pyrealsense2 as rs

        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.camera_to_scene = _camera_to_scene(camera_to_scene)
        self._frames = frames
        self._align = rs.align(rs.stream.color) if align_to_color else None
        self.timeout_s = float(timeout_s)
        self._stop = stop

    @classmethod
    def open(
        cls,
        camera_to_scene: np.ndarray | str | Path,
        *,
        serial: str | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        **kwargs: Any,
    ) -> "RealSenseCamera":
        """Start a connected camera (``serial`` or the first one) streaming z16 depth and rgb8 colour."""
        import pyrealsense2 as rs

        camera_to_scene = _camera_to_scene(camera_to_scene)
        pipeline, config = rs.pipeline(), rs.config()
        if serial is not None:
            config.enable_device(serial)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        try:
            pipeline.start(config)
        except RuntimeError as error:
            which = f"serial {serial}" if serial is not None else "any camera"
            raise CameraNotFoundError(f"could not start a RealSense ({which}, {width}x{height} @ {fps} fps "
                                      f"z16 + rgb8): {error}") from None
        return cls._started(pipeline, camera_to_scene, pipeline.stop, kwargs)

    @classmethod
    def from_device(
        cls,
        device: Any,
        camera_to_scene: np.ndarray | str | Path,
        *,
        width: int | None = None,
        height: int | None = None,
        fps: int | None = None,
        **kwargs: Any,
    ) -> "RealSenseCamera":
        """Open the depth (z16) and colour stream profiles of ``device``'s sensors into a syncer.

        ``device`` is any ``rs.device``, e.g. an ``rs.software_device`` whose sensors the caller feeds.
        ``width``, ``height``, ``fps`` select the profiles (None: the first of each stream).
        """
        import pyrealsense2 as rs

        camera_to_scene = _camera_to_scene(camera_to_scene)
        wanted = {rs.stream.depth: (rs.format.z16,),
                  rs.stream.color: (rs.format.rgb8, rs.format.bgr8, rs.format.rgba8, rs.format.bgra8)}
        chosen: dict[Any, tuple[Any, Any]] = {}
        for sensor in device.query_sensors():
            for profile in sensor.get_stream_profiles():
                stream = profile.stream_type()
                if stream not in wanted or stream in chosen or profile.format() not in wanted[stream]:
                    continue
                video = profile.as_video_stream_profile()
                found = (video.width(), video.height(), profile.fps())
                if all(want is None or want == got for want, got in zip((width, height, fps), found)):
                    chosen[stream] = (sensor, profile)
        missing = [str(s) for s in wanted if s not in chosen]
        if missing:
            raise ValueError(f"device has no matching stream profile for {missing} (width={width}, "
                             f"height={height}, fps={fps})")
        syncer = rs.syncer()
        sensors: list[Any] = []
        for sensor, _ in chosen.values():
            if not any(sensor is s for s in sensors):
                sensors.append(sensor)
        for sensor in sensors:
            sensor.open([p for s, p in chosen.values() if s is sensor])
            sensor.start(syncer)

        def stop() -> None:
            for sensor in sensors:
                sensor.stop()
                sensor.close()

        return cls._started(syncer, camera_to_scene, stop, kwargs)

    @classmethod
    def _started(cls, frames: FrameSource, camera_to_scene: np.ndarray, stop: Any, kwargs: dict) -> "RealSenseCamera":
        """The camera on already-started streams, stopping them again if the arguments are refused."""
        try:
            return cls(frames, camera_to_scene, stop=stop, **kwargs)
        except BaseException:
            stop()
            raise

    def read(self) -> RGBDFrame:
        """Wait for the next complete depth + colour frameset and return it as an :class:`RGBDFrame`.

        Raises:
            CameraTimeoutError: nothing complete arrived within ``timeout_s``.
        """
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining_ms = int((deadline - time.monotonic()) * 1000)
            if remaining_ms <= 0:
                raise CameraTimeoutError(f"no depth + colour frameset within {self.timeout_s} s")
            try:
                frameset = self._frames.wait_for_frames(remaining_ms)
            except RuntimeError as error:
                raise CameraTimeoutError(f"no depth + colour frameset within {self.timeout_s} s: {error}") from None
            if frameset.get_depth_frame() and frameset.get_color_frame():
                break
        if self._align is not None:
            frameset = self._align.process(frameset)
        depth, color = frameset.get_depth_frame(), frameset.get_color_frame()
        units = depth.get_units()
        if not units > 0:
            raise ValueError(f"the depth stream reports depth units of {units} m; the sensor must set depth_units")
        k = depth.profile.as_video_stream_profile().get_intrinsics()
        intrinsics = CameraIntrinsics(k.width, k.height, k.fx, k.fy, k.ppx, k.ppy)
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(units)
        return RGBDFrame(depth_m=depth_m, color=_color_rgb(color), intrinsics=intrinsics,
                         camera_to_scene=self.camera_to_scene.copy(), timestamp_s=depth.get_timestamp() / 1000.0)

    def close(self) -> None:
        """Stop streaming (idempotent)."""
        if self._stop is not None:
            stop, self._stop = self._stop, None
            stop()

    def __enter__(self) -> "RealSenseCamera":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
