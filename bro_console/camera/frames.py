"""RGB-D frames and the depth-image -> point-cloud conversion shared by every camera source.

The simulator's camera and a real RealSense produce the same :class:`RGBDFrame`; :func:`depth_to_cloud`
is the only place where a depth image becomes a point cloud, so the simulated and real perception paths
cannot drift apart.

Conventions: pinhole intrinsics in pixels, OpenCV camera frame (x right, y down, z forward), depth in
metres along the optical axis (0 = no return). ``camera_to_scene`` is the 4x4 rigid transform taking
camera-frame points to the scene frame (the resection surface is z = 0 of the scene frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a depth camera.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, vertical_fov_deg: float) -> "CameraIntrinsics":
        """Square-pixel intrinsics with the principal point at the image centre."""
        fy = 0.5 * height / np.tan(np.deg2rad(vertical_fov_deg) / 2.0)
        return cls(width, height, float(fy), float(fy), (width - 1) / 2.0, (height - 1) / 2.0)

    def matrix(self) -> np.ndarray:
        """The 3x3 matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Pixel coordinates (u, v) = (f_x x / z + c_x, f_y y / z + c_y) of camera-frame points (OpenCV axes).

        Args:
            points_camera: (n, 3) metres, camera frame.

        Returns:
            (n, 2) float64; NaN for points at or behind the camera (z <= 0).
        """
        p = np.asarray(points_camera, dtype=np.float64).reshape(-1, 3)
        z = np.where(p[:, 2] > 1e-9, p[:, 2], np.nan)
        return np.column_stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy])


@dataclass(frozen=True)
class CameraPose:
    """A depth camera's intrinsics and where it is.

    Attributes:
        intrinsics: pinhole intrinsics of the depth image.
        camera_to_scene: (4, 4) float64 rigid transform, camera frame (OpenCV: x right, y down,
            z forward) -> scene frame.
    """

    intrinsics: CameraIntrinsics
    camera_to_scene: np.ndarray

    def __post_init__(self) -> None:
        if np.shape(self.camera_to_scene) != (4, 4):
            raise ValueError(f"camera_to_scene must have shape (4, 4), got {np.shape(self.camera_to_scene)}")


@dataclass(frozen=True)
class RGBDFrame:
    """One aligned colour + depth frame.

    Attributes:
        depth_m: (H, W) float32, metres along the optical axis; 0 where there is no return.
        color: (H, W, 3) uint8 RGB, aligned to the depth image.
        intrinsics: the depth image's intrinsics.
        camera_to_scene: (4, 4) float64 rigid transform, camera frame (OpenCV) -> scene frame.
        timestamp_s: acquisition time in seconds (0.0 when unknown).
    """

    depth_m: np.ndarray
    color: np.ndarray
    intrinsics: CameraIntrinsics
    camera_to_scene: np.ndarray
    timestamp_s: float = 0.0

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.depth_m.shape != (h, w):
            raise ValueError(f"depth_m must have shape ({h}, {w}), got {self.depth_m.shape}")
        if self.color.shape != (h, w, 3):
            raise ValueError(f"color must have shape ({h}, {w}, 3), got {self.color.shape}")
        if self.camera_to_scene.shape != (4, 4):
            raise ValueError(f"camera_to_scene must have shape (4, 4), got {self.camera_to_scene.shape}")


def depth_to_cloud(
    frame: RGBDFrame, *, min_depth_m: float = 0.07, max_depth_m: float = 0.5, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image into a scene-frame point cloud.

    For pixel (u, v) with depth z: x_c = (u - cx) z / fx, y_c = (v - cy) z / fy, z_c = z; then
    p_scene = R p_c + t with [R | t] = ``camera_to_scene``. Pixels outside [min_depth_m, max_depth_m]
    (the D405 works from about 7 to 50 cm) or non-finite are dropped.

    Args:
        frame: the RGB-D frame.
        min_depth_m, max_depth_m: valid depth range in metres.
        stride: keep every ``stride``-th pixel in both directions.

    Returns:
        points: (n, 3) float64, metres, scene frame.
        colors: (n, 3) uint8 RGB of the same pixels.
    """
    k = frame.intrinsics
    depth = frame.depth_m[::stride, ::stride].astype(np.float64)
    v, u = np.mgrid[0 : k.height : stride, 0 : k.width : stride]
    valid = np.isfinite(depth) & (depth >= min_depth_m) & (depth <= max_depth_m)
    z = depth[valid]
    x = (u[valid] - k.cx) * z / k.fx
    y = (v[valid] - k.cy) * z / k.fy
    cam = np.stack([x, y, z], axis=1)
    rotation, translation = frame.camera_to_scene[:3, :3], frame.camera_to_scene[:3, 3]
    points = cam @ rotation.T + translation
    colors = frame.color[::stride, ::stride][valid]
    return points, colors


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera-to-scene transform of an OpenCV camera at ``eye`` looking at ``target``.

    Args:
        eye, target: (3,) metres, scene frame.
        up: (3,) scene-frame direction that appears "up" in the image (image -y).

    Returns:
        (4, 4) float64 camera -> scene transform.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: the up vector is parallel to the viewing direction")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    transform = np.eye(4)
    transform[:3, 0], transform[:3, 1], transform[:3, 2], transform[:3, 3] = right, down, forward, eye
    return transform
