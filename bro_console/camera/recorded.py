"""Recorded camera data played back in order: a folder of depth images, or a folder of point clouds.

Depth folder (:class:`RecordedFrames`, yields :class:`RGBDFrame`, turned into clouds by the shared
:func:`bro_console.camera.frames.depth_to_cloud` like every other source)::

    camera.json          {"intrinsics": {"width", "height", "fx", "fy", "cx", "cy"},
                          "camera_to_scene": 4x4 rows, "depth_scale_m": 0.001 (PNG units, optional)}
    depth_0000.png       16-bit PNG, depth in units of depth_scale_m (default 1 mm), 0 = no return
    depth_0001.npy       or (H, W) float, metres
    color_0000.png       optional 8-bit RGB (or color_NNNN.npy (H, W, 3) uint8); all frames or none

Cloud folder (:class:`RecordedClouds`, yields ``(points, colors)``)::

    cloud_0000.npy       (n, 3) float metres, or (n, 6) with RGB 0-255 in columns 3-5
    cloud_0001.ply       or a PLY file (read with open3d)
    camera_to_scene.json optional calibration (see :mod:`bro_console.camera.calibration`): the clouds are
                         in the camera frame and are moved to the scene frame; without it they are
                         taken to be in the scene frame already

Files are ordered by the number in their name. Missing pieces are reported when the folder is opened;
a corrupt file is reported, with its path, when it is read. A recording is untrusted input: its files must
be regular files in the folder (a symlink is refused), camera.json has size and depth limits, and an image
or array is size-checked on its header before it is decoded (:mod:`bro_console.untrusted`).
"""

from __future__ import annotations

import io
import re
from abc import ABC, abstractmethod
from collections.abc import Iterator
from pathlib import Path
from typing import Generic, TypeVar

import numpy as np

from bro_console.camera.calibration import check_rigid_transform, load_camera_to_scene
from bro_console.camera.frames import CameraIntrinsics, RGBDFrame
from bro_console.untrusted import (
    MAX_IMAGE_PIXELS,
    UntrustedInputError,
    check_image_size,
    folder_member,
    read_bounded,
    read_json,
    read_npy,
    regular_file_size,
)

T = TypeVar("T")
MAX_CLOUD_BYTES = 2**30
"""Largest point-cloud file read (a 1280 x 720 cloud of float64 xyz + colour is 44 MB)."""
_CAMERA_JSON_BYTES = 2**20
_NUMBERED = re.compile(r"^(depth|color|cloud)_(\d+)\.(png|npy|ply)$")


def _npy_bytes(shape: tuple[int, int], per_pixel: int) -> int:
    """Most bytes a ``.npy`` image of ``shape`` with ``per_pixel`` bytes per pixel may take (+ its header)."""
    return shape[0] * shape[1] * per_pixel + 4096


class RecordingError(ValueError):
    """A recording folder or one of its files is missing, malformed or corrupt."""


class RecordingExhaustedError(IndexError):
    """:meth:`read` was called after the last recorded item."""


def _numbered(folder: Path, kind: str, suffixes: tuple[str, ...]) -> dict[int, Path]:
    """The ``<kind>_NNNN.<suffix>`` files of ``folder`` by number; each must be a regular file there, not a
    symlink (RecordingError otherwise: a recording never reads a file outside its folder)."""
    found: dict[int, Path] = {}
    for path in folder.iterdir():
        match = _NUMBERED.match(path.name)
        if not match or match.group(1) != kind or match.group(3) not in suffixes:
            continue
        _member(folder, path)
        number = int(match.group(2))
        if number in found:
            raise RecordingError(f"{folder}: two {kind} files for frame {number}: {found[number].name}, {path.name}")
        found[number] = path
    return dict(sorted(found.items()))


def _member(folder: Path, path: Path) -> Path:
    try:
        return folder_member(folder, path)
    except UntrustedInputError as error:
        raise RecordingError(str(error)) from None


def _read_png(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """The PNG ``path``; its header must declare ``shape`` (height, width), checked before it is decoded.

    The file is read into memory first (at most 8 bytes a pixel + 64 kB), so that a chunk declaring a huge
    length cannot make PIL allocate it.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        data = read_bounded(path, _npy_bytes(shape, 8) + 2**16)
        with Image.open(io.BytesIO(data), formats=["PNG"]) as image:
            check_image_size(image, str(path))
            if image.size != (shape[1], shape[0]):
                raise RecordingError(f"{path} is {image.size[0]} x {image.size[1]} pixels; camera.json says "
                                     f"{shape[1]} x {shape[0]}")
            image.load()
            return np.asarray(image)
    except (Image.DecompressionBombError, UntrustedInputError) as error:  # PIL's own check, on the header too
        raise RecordingError(f"{path} is refused before decoding: {error}") from None
    except (OSError, UnidentifiedImageError, SyntaxError) as error:
        raise RecordingError(f"{path} is not a readable PNG: {error}") from None


def _read_npy(path: Path, max_bytes: int) -> np.ndarray:
    try:
        return read_npy(path, max_bytes)
    except UntrustedInputError as error:
        raise RecordingError(str(error)) from None


class _Recording(ABC, Generic[T]):
    """Indexable, iterable, and readable in order like a camera."""

    def __init__(self) -> None:
        self._next = 0

    @abstractmethod
    def __len__(self) -> int: ...

    @abstractmethod
    def __getitem__(self, index: int) -> T: ...

    def __iter__(self) -> Iterator[T]:
        return (self[i] for i in range(len(self)))

    def read(self) -> T:
        """The next item in order; RecordingExhaustedError after the last one."""
        if self._next >= len(self):
            raise RecordingExhaustedError(f"all {len(self)} recorded items have been read")
        item = self[self._next]
        self._next += 1
        return item

    def _check_index(self, index: int) -> int:
        resolved = index + len(self) if index < 0 else index
        if not 0 <= resolved < len(self):
            raise IndexError(f"item {index} is out of range: the recording has {len(self)}")
        return resolved


class RecordedFrames(_Recording[RGBDFrame]):
    """A folder of depth images (+ optional colour) with ``camera.json``; see the module docstring.

    Args:
        folder: the recording folder.
    """

    def __init__(self, folder: str | Path) -> None:
        super().__init__()
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise RecordingError(f"recording folder {self.folder} does not exist")
        self.intrinsics, self.camera_to_scene, self.depth_scale_m = self._read_camera_json()
        self._depth = list(_numbered(self.folder, "depth", ("png", "npy")).items())
        if not self._depth:
            raise RecordingError(f"{self.folder} holds no depth_NNNN.png / depth_NNNN.npy files")
        colors = _numbered(self.folder, "color", ("png", "npy"))
        if colors and set(colors) != {n for n, _ in self._depth}:
            missing = sorted({n for n, _ in self._depth} ^ set(colors))
            raise RecordingError(f"{self.folder}: colour images must match the depth images; unmatched frames "
                                 f"{missing[:10]}")
        self._colors = colors

    def _read_camera_json(self) -> tuple[CameraIntrinsics, np.ndarray, float]:
        path = self.folder / "camera.json"
        if not path.is_file():
            raise RecordingError(f"{self.folder} has no camera.json (intrinsics and camera_to_scene)")
        try:
            content = read_json(_member(self.folder, path), max_bytes=_CAMERA_JSON_BYTES)
            k = content["intrinsics"]
            intrinsics = CameraIntrinsics(int(k["width"]), int(k["height"]), float(k["fx"]), float(k["fy"]),
                                          float(k["cx"]), float(k["cy"]))
            transform = check_rigid_transform(content["camera_to_scene"], f"camera_to_scene in {path}")
            depth_scale_m = float(content.get("depth_scale_m", 0.001))
        except (ValueError, KeyError, TypeError, OverflowError) as error:
            raise RecordingError(f"{path} is malformed: {error!r}") from None
        if intrinsics.width < 1 or intrinsics.height < 1 or intrinsics.fx <= 0 or intrinsics.fy <= 0:
            raise RecordingError(f"{path}: intrinsics must have positive size and focal lengths, got {intrinsics}")
        if intrinsics.width * intrinsics.height > MAX_IMAGE_PIXELS:
            raise RecordingError(f"{path}: {intrinsics.width} x {intrinsics.height} pixels is over the limit of "
                                 f"{MAX_IMAGE_PIXELS}")
        if not depth_scale_m > 0:
            raise RecordingError(f"{path}: depth_scale_m must be > 0, got {depth_scale_m}")
        return intrinsics, transform, depth_scale_m

    def __len__(self) -> int:
        return len(self._depth)

    def __getitem__(self, index: int) -> RGBDFrame:
        number, path = self._depth[self._check_index(index)]
        shape = (self.intrinsics.height, self.intrinsics.width)
        if path.suffix == ".png":
            raw = _read_png(path, shape)
            if raw.ndim != 2 or raw.dtype not in (np.uint16, np.int32) or raw.min() < 0 or raw.max() >= 2**16:
                raise RecordingError(f"{path} must be a 16-bit single-channel PNG, got {raw.dtype} {raw.shape}")
            depth_m = raw.astype(np.float32) * np.float32(self.depth_scale_m)
        else:
            depth_m = _read_npy(path, _npy_bytes(shape, 8))
            if depth_m.dtype.kind != "f":
                raise RecordingError(f"{path} must hold float depth in metres, got {depth_m.dtype}")
            depth_m = depth_m.astype(np.float32)
        if depth_m.shape != shape:
            raise RecordingError(f"{path} has shape {depth_m.shape}; camera.json says {shape}")
        if number in self._colors:
            color_path = self._colors[number]
            color = (_read_png(color_path, shape) if color_path.suffix == ".png"
                     else _read_npy(color_path, _npy_bytes(shape, 3)))
            if color.shape != (*shape, 3) or color.dtype != np.uint8:
                raise RecordingError(f"{color_path} must be {shape[0]}x{shape[1]} 8-bit RGB, got {color.dtype} "
                                     f"{color.shape}")
        else:
            color = np.zeros((*shape, 3), np.uint8)
        return RGBDFrame(depth_m=depth_m, color=color, intrinsics=self.intrinsics,
                         camera_to_scene=self.camera_to_scene.copy(), timestamp_s=0.0)


class RecordedClouds(_Recording[tuple[np.ndarray, "np.ndarray | None"]]):
    """A folder of point clouds (``cloud_NNNN.npy`` / ``.ply``); see the module docstring.

    Items are ``(points, colors)``: points (n, 3) float64, metres, scene frame; colors (n, 3) uint8 RGB
    or None when the file has none.
    """

    def __init__(self, folder: str | Path) -> None:
        super().__init__()
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise RecordingError(f"recording folder {self.folder} does not exist")
        self._clouds = list(_numbered(self.folder, "cloud", ("npy", "ply")).values())
        if not self._clouds:
            raise RecordingError(f"{self.folder} holds no cloud_NNNN.npy / cloud_NNNN.ply files")
        calibration = [_member(self.folder, p)
                       for p in (self.folder / "camera_to_scene.json", self.folder / "camera_to_scene.npy")
                       if p.is_file() or p.is_symlink()]
        if len(calibration) > 1:
            raise RecordingError(f"{self.folder} has both camera_to_scene.json and camera_to_scene.npy")
        self.camera_to_scene = load_camera_to_scene(calibration[0]) if calibration else np.eye(4)

    def __len__(self) -> int:
        return len(self._clouds)

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray | None]:
        path = self._clouds[self._check_index(index)]
        if path.suffix == ".npy":
            data = _read_npy(path, MAX_CLOUD_BYTES)
            if data.ndim != 2 or data.shape[1] not in (3, 6) or data.dtype.kind not in "fiu":
                raise RecordingError(f"{path} must be an (n, 3) or (n, 6) numeric array, got {data.dtype} {data.shape}")
            points = data[:, :3].astype(np.float64)
            colors = None
            if data.shape[1] == 6:
                if data[:, 3:].min() < 0 or data[:, 3:].max() > 255:
                    raise RecordingError(f"{path}: colour columns must lie in 0..255")
                colors = data[:, 3:].astype(np.uint8)
        else:
            points, colors = self._read_ply(path)
        if not np.all(np.isfinite(points)):
            raise RecordingError(f"{path} holds non-finite points")
        rotation, translation = self.camera_to_scene[:3, :3], self.camera_to_scene[:3, 3]
        return points @ rotation.T + translation, colors

    @staticmethod
    def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
        import open3d as o3d

        try:
            regular_file_size(path, MAX_CLOUD_BYTES)
        except UntrustedInputError as error:
            raise RecordingError(str(error)) from None
        with path.open("rb") as file:
            magic = file.read(3)
        if magic != b"ply":
            raise RecordingError(f"{path} is not a PLY file")
        cloud = o3d.io.read_point_cloud(str(path), format="ply")  # type: ignore[arg-type]  # open3d accepts str paths
        if not cloud.has_points():
            raise RecordingError(f"{path} holds no points or could not be parsed")
        points = np.asarray(cloud.points, dtype=np.float64)
        colors = np.round(np.asarray(cloud.colors) * 255).astype(np.uint8) if cloud.has_colors() else None
        return points, colors
