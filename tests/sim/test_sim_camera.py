"""Simulated depth camera: depth image, cloud and visibility checked against trimesh's own ray caster."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector

from bro_console.camera.frames import depth_to_cloud
from bro_console.sim.camera import SimCamera
from bro_console.sim.config import load_scene_config
from bro_console.sim.scene import Scene


def _scene_and_camera(name: str = "box", seed: int = 2) -> tuple[Scene, SimCamera, tuple[np.ndarray, np.ndarray]]:
    config = load_scene_config(name)
    scene = Scene.sample(config, seed)
    return scene, SimCamera.from_config(config.camera), (scene.mesh.nodes, scene.mesh.surface_faces())


def _first_hit(mesh: trimesh.Trimesh, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Distance along each (unit) direction to the first hit, inf for a miss (trimesh, pure numpy)."""
    locations, ray_index, _ = RayMeshIntersector(mesh).intersects_location(origins, directions, multiple_hits=True)
    first = np.full(origins.shape[0], np.inf)
    distance = np.einsum("ij,ij->i", locations - origins[ray_index], directions[ray_index])
    np.minimum.at(first, ray_index, distance)
    return first


@pytest.mark.parametrize("name", ["box", "ellipsoid"])
def test_depth_image_matches_trimesh_ray_cast(name: str) -> None:
    scene, camera, tissue = _scene_and_camera(name)
    frame = camera.render(tissue)
    k = frame.intrinsics
    assert frame.depth_m.dtype == np.float32 and (frame.depth_m > 0).sum() > 2000
    rng = np.random.default_rng(0)
    v, u = rng.integers(0, k.height, 400), rng.integers(0, k.width, 400)
    cam_dirs = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.size)], axis=1)
    dirs = cam_dirs @ frame.camera_to_scene[:3, :3].T
    norm = np.linalg.norm(dirs, axis=1)
    origins = np.broadcast_to(camera.eye, dirs.shape).copy()
    hit = _first_hit(trimesh.Trimesh(*tissue, process=False), origins, dirs / norm[:, None])
    expected = np.where(np.isfinite(hit), hit / norm, 0.0)
    assert np.allclose(frame.depth_m[v, u], expected, atol=1e-5)


def test_cloud_lies_on_the_tissue_surface() -> None:
    scene, camera, tissue = _scene_and_camera("cylinder")
    frame = camera.render(tissue)
    cloud = camera.cloud(frame)
    assert np.array_equal(cloud, depth_to_cloud(frame, min_depth_m=0.07, max_depth_m=0.5)[0])
    sample = cloud[:: max(1, cloud.shape[0] // 300)]
    _, distance, _ = trimesh.proximity.closest_point(trimesh.Trimesh(*tissue, process=False), sample)
    assert distance.max() < 1e-5


def test_occluder_blocks_depth_and_visibility() -> None:
    scene, camera, tissue = _scene_and_camera("box")
    plate_vertices = np.array([[-0.2, -0.2, 0.05], [0.2, -0.2, 0.05], [0.2, 0.0, 0.05], [-0.2, 0.0, 0.05]])
    plate = (plate_vertices, np.array([[0, 1, 2], [0, 2, 3]]))
    free = camera.render(tissue)
    blocked = camera.render(tissue, [plate])
    cloud = camera.cloud(blocked)
    assert (blocked.depth_m > 0).sum() < (free.depth_m > 0).sum()
    # Nothing behind the plate (as seen from the camera) is returned.
    assert np.all(cloud[:, 1] > -0.05)
    outside = ~scene.in_footprint(scene.query_points)
    points = scene.query_points[outside]
    visible_free = camera.visible(points, tissue)
    visible_blocked = camera.visible(points, tissue, [plate])
    assert np.all(visible_blocked <= visible_free)
    near_side = points[:, 1] < -0.06
    assert visible_free[near_side].any() and not visible_blocked[near_side].any()


def test_visibility_matches_trimesh_and_rest_tissue_hides_its_footprint() -> None:
    scene, camera, tissue = _scene_and_camera("box", seed=4)
    q = scene.query_points
    visible = camera.visible(q, tissue)
    offsets = q - camera.eye
    distance = np.linalg.norm(offsets, axis=1)
    hit = _first_hit(trimesh.Trimesh(*tissue, process=False), np.broadcast_to(camera.eye, q.shape).copy(), offsets / distance[:, None])
    expected = (hit >= distance - 5e-4) & camera.in_view(q)
    assert np.array_equal(visible, expected)
    inside = np.abs(q[:, :2]).max(axis=1) < 0.5 * min(scene.length_m, scene.width_m) - 0.005
    assert not visible[inside].any()
    assert visible[~scene.in_footprint(q)].mean() > 0.8
