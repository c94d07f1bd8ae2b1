"""The simulator's fixed depth camera: renders an :class:`RGBDFrame` of the (deformed) tissue surface.

A D405-like pinhole camera at a fixed pose looks down at an angle onto the tissue (pose and intrinsics
from :class:`~bro_console.sim.config.CameraConfig`). Each pixel's ray is cast against the tissue surface
and any extra occluder meshes (the arm) with open3d's ``RaycastingScene``. The depth image is
tissue-segmented, as the perception path expects: a pixel whose first hit is the tissue returns its
optical-axis depth; a pixel that sees an occluder first, or nothing, returns 0 (no return). The cloud comes
from :func:`bro_console.camera.frames.depth_to_cloud` only, exactly as for a real RealSense.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import open3d as o3d

from bro_console.camera.frames import CameraIntrinsics, RGBDFrame, depth_to_cloud, look_at
from bro_console.sim.config import CameraConfig

TriangleMesh = tuple[np.ndarray, np.ndarray]
"""(vertices (n, 3) float, metres, scene frame; triangles (m, 3) int vertex indices)."""

TISSUE_RGB = np.array([214, 120, 120], dtype=np.float64)
OCCLUDER_RGB = np.array([150, 150, 160], dtype=np.float64)
VISIBILITY_TOLERANCE_M = 5e-4


def _raycasting_scene(tissue: TriangleMesh, occluders: Sequence[TriangleMesh]) -> o3d.t.geometry.RaycastingScene:
    """A ray-casting scene whose geometry id 0 is the tissue and ids 1.. the occluders."""
    scene = o3d.t.geometry.RaycastingScene()
    for vertices, triangles in (tissue, *occluders):
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),  # type: ignore[call-overload]  # open3d's stubs omit numpy arrays
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),  # type: ignore[call-overload]  # open3d's stubs omit numpy arrays
        )
    return scene


@dataclass(frozen=True)
class SimCamera:
    """A fixed pinhole depth camera.

    Attributes:
        intrinsics: pixel intrinsics of the depth image.
        camera_to_scene: (4, 4) float64, OpenCV camera frame -> scene frame.
        min_depth_m, max_depth_m: valid depth range (points outside are not observed).
    """

    intrinsics: CameraIntrinsics
    camera_to_scene: np.ndarray
    min_depth_m: float = 0.07
    max_depth_m: float = 0.5

    @classmethod
    def from_config(cls, config: CameraConfig) -> "SimCamera":
        """The camera at ``config.eye_m`` looking at ``config.target_m`` with scene +y as image up."""
        intrinsics = CameraIntrinsics.from_fov(config.width, config.height, config.vertical_fov_deg)
        pose = look_at(np.array(config.eye_m), np.array(config.target_m), np.array([0.0, 1.0, 0.0]))
        return cls(intrinsics, pose, config.min_depth_m, config.max_depth_m)

    @property
    def eye(self) -> np.ndarray:
        """(3,) camera centre, metres, scene frame."""
        return self.camera_to_scene[:3, 3].copy()

    @cached_property
    def _pixel_rays(self) -> np.ndarray:
        """(H*W, 6) float32 rays (origin, direction) whose direction has unit optical-axis component, so a
        hit parameter t equals the pixel's depth."""
        k = self.intrinsics
        v, u = np.mgrid[0 : k.height, 0 : k.width]
        cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, dtype=np.float64)], axis=-1)
        directions = cam.reshape(-1, 3) @ self.camera_to_scene[:3, :3].T
        origins = np.broadcast_to(self.eye, directions.shape)
        return np.concatenate([origins, directions], axis=1).astype(np.float32)

    def render(
        self,
        tissue: TriangleMesh,
        occluders: Sequence[TriangleMesh] = (),
        *,
        timestamp_s: float = 0.0,
        seen: Sequence[tuple[TriangleMesh, tuple[int, int, int]]] = (),
    ) -> RGBDFrame:
        """Render the tissue-segmented depth image and a Lambert-shaded colour image.

        Args:
            tissue: the tissue's boundary surface (vertices (n, 3) metres, scene frame; triangles (m, 3)).
            occluders: further meshes (the arm) that block the view but return no depth.
            timestamp_s: stamped on the frame.
            seen: further meshes that return depth like the tissue, each with its RGB colour (registration
                renders the resection surface and the tool-tip marker this way).

        Returns:
            The frame; depth_m (H, W) float32 metres, 0 where no tissue (or ``seen`` mesh) is seen first or
            out of range.
        """
        k = self.intrinsics
        meshes = (*occluders, *(mesh for mesh, _ in seen))
        hits = _raycasting_scene(tissue, meshes).cast_rays(o3d.core.Tensor(self._pixel_rays))  # type: ignore[call-overload]  # open3d's stubs omit numpy arrays
        t_hit = hits["t_hit"].numpy().reshape(k.height, k.width)
        hit = np.isfinite(t_hit)
        geometry = np.where(hit, hits["geometry_ids"].numpy().reshape(k.height, k.width), 0).astype(np.int64)
        returns = hit & ((geometry == 0) | (geometry > len(occluders)))
        in_range = (t_hit >= self.min_depth_m) & (t_hit <= self.max_depth_m)
        depth = np.where(returns & in_range, t_hit, 0.0).astype(np.float32)

        normals = hits["primitive_normals"].numpy().reshape(k.height, k.width, 3)
        view = self.camera_to_scene[:3, 2]
        shade = 0.35 + 0.65 * np.abs(normals @ view)
        palette = np.array([TISSUE_RGB, *([OCCLUDER_RGB] * len(occluders)), *(rgb for _, rgb in seen)], np.float64)
        color = np.where(hit[..., None], palette[geometry] * shade[..., None], 0.0).astype(np.uint8)
        return RGBDFrame(depth, color, k, self.camera_to_scene.copy(), timestamp_s)

    def cloud(self, frame: RGBDFrame) -> np.ndarray:
        """(n, 3) float64 scene-frame point cloud of ``frame`` via :func:`depth_to_cloud`, metres."""
        points, _ = depth_to_cloud(frame, min_depth_m=self.min_depth_m, max_depth_m=self.max_depth_m)
        return points

    def visible(
        self,
        points: np.ndarray,
        tissue: TriangleMesh,
        occluders: Sequence[TriangleMesh] = (),
        *,
        tolerance_m: float = VISIBILITY_TOLERANCE_M,
    ) -> np.ndarray:
        """Which points the camera sees: inside the image and depth range, and the ray from the camera
        centre to the point meets no surface more than ``tolerance_m`` before the point.

        Args:
            points: (n, 3) float64, metres, scene frame.
            tissue, occluders: the meshes that can block the view.

        Returns:
            (n,) bool.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (n, 3), got {points.shape}")
        offsets = points - self.eye
        distance = np.linalg.norm(offsets, axis=1)
        rays = np.concatenate([np.broadcast_to(self.eye, offsets.shape), offsets / distance[:, None]], axis=1)
        t_hit = _raycasting_scene(tissue, occluders).cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"]  # type: ignore[call-overload]  # open3d's stubs omit numpy arrays
        unblocked = t_hit.numpy() >= distance - tolerance_m
        return unblocked & self.in_view(points)

    def in_view(self, points: np.ndarray) -> np.ndarray:
        """(n,) bool: the points project inside the image and lie within the valid depth range."""
        k = self.intrinsics
        scene_to_camera = np.linalg.inv(self.camera_to_scene)
        cam = np.asarray(points, dtype=np.float64) @ scene_to_camera[:3, :3].T + scene_to_camera[:3, 3]
        z = cam[:, 2]
        safe_z = np.where(z > 0, z, 1.0)
        u = k.fx * cam[:, 0] / safe_z + k.cx
        v = k.fy * cam[:, 1] / safe_z + k.cy
        inside = (u >= -0.5) & (u <= k.width - 0.5) & (v >= -0.5) & (v <= k.height - 0.5)
        return inside & (z >= self.min_depth_m) & (z <= self.max_depth_m)
