"""A synthetic console step (no simulator, no loop): for tests, the console benchmark and trying the UI.

Everything is made up: a box of tissue on S, a 30 x 30 query grid with smooth layers (two attachment bumps),
a retraction proposal, incision candidates, one cut disc and a camera.
"""

from __future__ import annotations

import numpy as np

from bro_console.camera.frames import CameraIntrinsics, CameraPose, look_at
from bro_console.console import view_state as vs
from bro_console.loop.array_types import Floats, Indices


def box_mesh(size_m: tuple[float, float, float], *, subdivisions: int = 3) -> tuple[Floats, Indices]:
    """A closed box resting on z = 0, centred on the origin in xy, subdivided into small triangles.

    Returns vertices (V, 3) metres, faces (F, 3) int.
    """
    import trimesh

    box = trimesh.creation.box(extents=size_m)
    box.apply_translation([0.0, 0.0, size_m[2] / 2])
    v, f = box.vertices, box.faces
    for _ in range(subdivisions):
        v, f = trimesh.remesh.subdivide(v, f)
    return np.asarray(v), np.asarray(f)


def demo_view(step: int = 0, *, latest_step: int | None = None, seed: int = 7, subdivisions: int = 3,
              cloud_points: int | None = None) -> vs.ConsoleView:
    """One synthetic step: a 10 x 8 x 1.2 cm box over a 30 x 30 grid (5 mm), smooth layers, a proposal.

    Args:
        step, latest_step: the step shown and the newest step.
        seed: seed of the classifier-vote noise and the cloud noise.
        subdivisions: loop subdivisions of the box surface (12 * 4**subdivisions triangles).
        cloud_points: size of the observed cloud (default: the box's top-face vertices).
    """
    rng = np.random.default_rng(seed + step)
    g = (np.arange(30) - 14.5) * 0.005
    xx, yy = np.meshgrid(g, g, indexing="xy")
    query = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(900)])
    centres = np.array([[0.03, 0.02], [-0.035, -0.02]])
    d2 = ((query[:, None, :2] - centres[None]) ** 2).sum(-1)
    mean = np.clip(np.exp(-d2 / (2 * 0.012**2)).sum(1), 0, 1) * (0.95 - 0.1 * step) + 0.02
    std = 0.05 + 0.2 * np.exp(-((query[:, 0] + 0.01) ** 2 + (query[:, 1] - 0.03) ** 2) / (2 * 0.02**2))
    acquisition = mean + 2.0 * std
    votes = np.clip(mean + rng.normal(0, 0.1, 900), 0, 1)
    occluded = (query[:, 0] > 0.045).astype(float)
    truth = (d2.min(1) < 0.01**2).astype(float)
    verts, faces = box_mesh((0.10, 0.08, 0.012), subdivisions=subdivisions)
    top = verts[verts[:, 2] > 0.011]
    if cloud_points is not None:
        top = np.column_stack([rng.uniform(-0.05, 0.05, cloud_points), rng.uniform(-0.04, 0.04, cloud_points),
                               np.full(cloud_points, 0.012)])
    cloud = top + rng.normal(0, 0.0003, top.shape)
    q_star = int(np.argmax(acquisition))
    angle = 0.4
    a, b = float(np.cos(angle)), float(np.sin(angle))
    c = float(query[q_star, :2] @ [a, b]) - 0.01
    lifted = query[:, :2] @ [a, b] >= c
    candidates = np.flatnonzero(mean > 0.6)
    cam = CameraIntrinsics.from_fov(320, 240, 55.0)
    camera_to_scene = look_at(np.array([-0.09, 0.13, 0.06]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    return vs.ConsoleView(
        step=step, tissue_vertices=verts, tissue_faces=faces, query_points=query,
        layers={vs.POSTERIOR_MEAN: mean, vs.POSTERIOR_STD: std, vs.ACQUISITION: acquisition,
                vs.CLASSIFIER_VOTES: votes, vs.OCCLUSION: occluded, vs.GROUND_TRUTH: truth},
        cloud_points=cloud, acquisition_index=q_star, retraction_plane=(a, b, c), lifted_mask=lifted,
        incision_candidates=candidates, cut_disc_centres=np.array([[-0.035, -0.02, 0.0]]),
        cut_disc_radii=np.array([0.012]), camera=CameraPose(cam, camera_to_scene),
        latest_step=latest_step, metrics_step=step, auprc=min(1.0, 0.45 + 0.12 * step), discs_left=max(0, 2 - step // 2),
        mode="supervised", acquisition_function="ei", pending_gate="retraction", proposal_id=(step + 1, 0),
        status="waiting for approval")
