"""Classifier training examples (paper Sec. Classifier Training): a random tissue, random discs, a random
retraction exposing a random acquisition point, the camera's cloud and the ground-truth labels.

Randomness: the scene is ``Scene.sample(config, seed)`` (stream ``default_rng(seed)``); q*, the plane and
the cloud subsample come from a second stream ``default_rng([seed, 1])``, so example ``seed`` shows exactly
the scene ``Scene.sample(config, seed)`` and the same seed gives a bit-identical example.

q* is uniform over the query points under the rest footprint; the plane is one draw of the planner's own
candidate distribution (:func:`bro_console.core.retraction.sample_retraction_planes`: uniform normal angle,
offset uniform between the grid's extreme and 5 mm short of q*), so the classifier trains on the
retractions the planner can choose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.core.retraction import RetractionPlane, sample_retraction_planes
from bro_console.sim.config import SceneConfig
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.errors import SimulationError
from bro_console.sim.scene import Scene

DEFAULT_CLOUD_POINTS = 2048


@dataclass(frozen=True, eq=False)
class TrainingExample:
    """One training example.

    Attributes:
        primitive: "box", "cylinder" or "ellipsoid"; seed: the example's seed.
        cloud: (n, 3) float32 partial point cloud, metres, scene frame (subsampled or padded to n).
        cloud_points_raw: number of cloud points before subsampling / padding.
        query_points: (N, 3) float64 query grid, metres, scene frame.
        labels: (N,) int64 in {0 not attached, 1 attached, 2 occluded}.
        truth: (N,) int64 plain attachment map in {0, 1}.
        plane: (a, b, c) of the retraction plane; q_star_index: index of the exposed acquisition point.
        inverted_elements, residual_n: the retraction solve's health.
    """

    primitive: str
    seed: int
    cloud: np.ndarray
    cloud_points_raw: int
    query_points: np.ndarray
    labels: np.ndarray
    truth: np.ndarray
    plane: tuple[float, float, float]
    q_star_index: int
    inverted_elements: int
    residual_n: float


def fixed_size_cloud(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Subsample (without replacement) or pad (by repeating random points) a cloud (m, 3) to (n, 3).

    Raises:
        SimulationError: the cloud is empty (the camera saw no tissue).
    """
    m = points.shape[0]
    if m == 0:
        raise SimulationError("the camera sees no tissue: empty point cloud")
    if m >= n:
        index = np.sort(rng.choice(m, size=n, replace=False))
    else:
        index = np.concatenate([np.arange(m), np.sort(rng.choice(m, size=n - m, replace=True))])
    return points[index]


def make_training_example(config: SceneConfig, seed: int, n_points: int = DEFAULT_CLOUD_POINTS) -> TrainingExample:
    """Simulate one random retraction of a random scene and return its cloud and labels (module docstring).

    Raises:
        ValueError: bad seed or n_points.
        bro_console.sim.errors.SimulationError: the retraction solve failed.
    """
    if int(n_points) != n_points or n_points < 1:
        raise ValueError(f"n_points must be a positive integer, got {n_points}")
    sim = SimulatedDissection(Scene.sample(config, seed))
    rng = np.random.default_rng([int(seed), 1])
    under = np.flatnonzero(sim.scene.in_footprint(sim.query_points))
    q_star = int(rng.choice(under))
    normals, offsets = sample_retraction_planes(sim.query_points, q_star, 1, rng)
    plane = RetractionPlane((float(normals[0, 0]), float(normals[0, 1])), float(offsets[0]))
    result = sim.retract(plane)
    raw = sim.cloud()
    cloud = fixed_size_cloud(raw, int(n_points), rng).astype(np.float32)
    return TrainingExample(
        primitive=sim.scene.primitive,
        seed=int(seed),
        cloud=cloud,
        cloud_points_raw=int(raw.shape[0]),
        query_points=sim.query_points.copy(),
        labels=sim.labels(),
        truth=sim.truth(),
        plane=plane.as_tuple(),
        q_star_index=q_star,
        inverted_elements=result.inverted_elements,
        residual_n=result.residual_n,
    )
