"""Ground-truth labels (SPEC section 3): the disc rule, and agreement with an independent ray cast."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector

from bro_console.core.retraction import RetractionPlane
from bro_console.sim.config import load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.labels import ATTACHED, NOT_ATTACHED, OCCLUDED, attachment_truth, classifier_labels, label_counts


def test_disc_rule_one_visible_point_makes_the_whole_disc_attached() -> None:
    visible = np.array([True, False, False, True, False, True, True])
    discs = [np.array([0, 1, 2]), np.array([4]), np.array([1, 4])]
    labels = classifier_labels(visible, discs)
    # disc 0 has visible point 0 -> all of 0, 1, 2 attached (1 and 2 although occluded);
    # disc 1 (point 4) fully occluded -> stays occluded; disc 2 shares point 1 with disc 0 -> 1 is attached.
    assert labels.tolist() == [ATTACHED, ATTACHED, ATTACHED, NOT_ATTACHED, OCCLUDED, NOT_ATTACHED, NOT_ATTACHED]
    assert attachment_truth(7, discs).tolist() == [1, 1, 1, 0, 1, 0, 0]
    assert label_counts(labels) == (3, 3, 1)
    with pytest.raises(ValueError, match="visible"):
        classifier_labels(visible[None], discs)


def _trimesh_labels(sim: SimulatedDissection, extra: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Labels from scratch: trimesh's numpy ray-triangle test for occlusion (tissue plus an ``extra``
    occluder), the paper's disc rule inline."""
    vertices, faces = sim.surface()
    if extra is not None:
        vertices, faces = np.vstack([vertices, extra[0]]), np.vstack([faces, extra[1] + vertices.shape[0]])
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    q = sim.query_points
    eye = sim.camera.eye
    offsets = q - eye
    distance = np.linalg.norm(offsets, axis=1)
    origins = np.broadcast_to(eye, q.shape).copy()
    directions = offsets / distance[:, None]
    locations, ray, _ = RayMeshIntersector(mesh).intersects_location(origins, directions, multiple_hits=True)
    along = np.einsum("ij,ij->i", locations - origins[ray], directions[ray])
    blocked = np.zeros(q.shape[0], dtype=bool)
    blocked[ray[along < distance[ray] - 5e-4]] = True
    visible = ~blocked & sim.camera.in_view(q)
    labels = np.where(visible, 0, 2)
    for i in sim.active_discs:
        points = sim.scene.discs[i].point_indices
        if visible[points].any():
            labels[points] = 1
    return labels


@pytest.mark.parametrize(
    ("name", "seed", "plane"),
    [("box", 1, ((0.0, 1.0), 0.0)), ("cylinder", 2, ((-0.6, -0.8), -0.01)), ("ellipsoid", 0, ((1.0, 0.0), -0.01))],
)
def test_labels_match_an_independent_ray_cast(name: str, seed: int, plane: tuple) -> None:
    sim = SimulatedDissection.sample(load_scene_config(name), seed)
    rest_labels = sim.labels()
    assert np.array_equal(rest_labels, _trimesh_labels(sim))
    sim.retract(RetractionPlane(*plane))
    labels = sim.labels()
    assert np.array_equal(labels, _trimesh_labels(sim))
    # The retraction exposes some of the rest footprint.
    under = sim.scene.in_footprint(sim.query_points)
    assert (labels[under] != OCCLUDED).sum() > (rest_labels[under] != OCCLUDED).sum() + 10
    truth = sim.truth()
    assert np.all(truth[labels == ATTACHED] == 1)


def test_the_arm_occludes_labels_and_cloud() -> None:
    sim = SimulatedDissection.sample(load_scene_config("box"), 1)
    sim.retract(RetractionPlane((0.0, -1.0), 0.0))
    free_labels, free_cloud = sim.labels(), sim.cloud()
    # A 2 cm wide bar (the arm's shaft) across the camera's view, 12 cm above the surface.
    bar = np.array([[-0.2, -0.05, 0.12], [0.2, -0.05, 0.12], [0.2, -0.03, 0.12], [-0.2, -0.03, 0.12]])
    arm = (bar, np.array([[0, 1, 2], [0, 2, 3]]))
    sim.occluders = (arm,)
    labels, cloud = sim.labels(), sim.cloud()
    assert np.array_equal(labels, _trimesh_labels(sim, arm))
    assert (labels == OCCLUDED).sum() > (free_labels == OCCLUDED).sum()
    assert cloud.shape[0] < free_cloud.shape[0]

