"""Classifier training examples (paper Sec. Classifier Training): a random tissue, random discs, a random
retraction exposing a random acquisition point, the camera's cloud and the ground-truth labels.

Randomness: the scene is ``Scene.sample(config, seed)`` (stream ``default_rng(seed)``); q*, the plane and
the cloud subsample come from a second stream ``default_rng([seed, 1])``, so example ``seed`` shows exactly
the scene ``Scene.sample(config, seed)`` and the same seed gives a bit-identical example.

q* is uniform over the query points under the rest footprint; the plane is one draw of the planner's own
candidate distribution for the plane family the loop uses
(:func:`bro_console.core.retraction.sample_retraction_planes`), so the classifier trains on the retractions
the planner can choose: ``"centre"`` (the paper's "random vertical plane parameters": a half-plane through
the tissue centre, direction uniform on the arc that lifts q*), ``"free"`` (offset uniform between the grid's
extreme and 5 mm short of q*) or ``"mix"`` (each retraction's family drawn 50 / 50).

Several retractions of one tissue (``retractions`` > 1) reuse the sampled scene, its mesh and the solver's
caches; each starts from rest (the tissue is released in between), so retraction r of tissue ``seed`` is
the same whatever came before it. Retraction r draws from ``default_rng([seed, 1, r])`` (r = 0:
``default_rng([seed, 1])``, as for a single example).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.core.retraction import PLANE_FAMILIES, RetractionPlane, sample_retraction_planes
from bro_console.sim.config import SceneConfig
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.errors import SimulationError
from bro_console.sim.scene import Scene

DEFAULT_CLOUD_POINTS = 2048
DATAGEN_PLANE_FAMILIES = (*PLANE_FAMILIES, "mix")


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
        plane_family: "centre" or "free", the family the plane was drawn from.
        retraction: r, which retraction of the tissue ``seed`` this is (0-based).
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
    plane_family: str
    retraction: int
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


def _retraction_rng(seed: int, retraction: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), 1] if retraction == 0 else [int(seed), 1, int(retraction)])


def make_training_examples(
    config: SceneConfig,
    seed: int,
    n_points: int = DEFAULT_CLOUD_POINTS,
    plane_family: str = "centre",
    retractions: int = 1,
) -> list[TrainingExample | SimulationError]:
    """Simulate ``retractions`` random retractions of the random scene ``seed`` (module docstring).

    Returns:
        One entry per retraction, in order: its example, or the :class:`SimulationError` its solve (or an
        empty cloud) raised; a failed retraction does not stop the others.

    Raises:
        ValueError: bad seed, n_points, plane_family or retractions.
    """
    if int(n_points) != n_points or n_points < 1:
        raise ValueError(f"n_points must be a positive integer, got {n_points}")
    if plane_family not in DATAGEN_PLANE_FAMILIES:
        raise ValueError(f"plane_family must be one of {DATAGEN_PLANE_FAMILIES}, got {plane_family!r}")
    if int(retractions) != retractions or retractions < 1:
        raise ValueError(f"retractions must be a positive integer, got {retractions}")
    sim = SimulatedDissection(Scene.sample(config, seed))
    under = np.flatnonzero(sim.scene.in_footprint(sim.query_points))
    centre = sim.tissue_centre()
    out: list[TrainingExample | SimulationError] = []
    for r in range(int(retractions)):
        rng = _retraction_rng(seed, r)
        q_star = int(rng.choice(under))
        family = plane_family if plane_family != "mix" else str(rng.choice(PLANE_FAMILIES))
        normals, offsets = sample_retraction_planes(sim.query_points, q_star, 1, rng, family=family, centre=centre)
        plane = RetractionPlane((float(normals[0, 0]), float(normals[0, 1])), float(offsets[0]))
        try:
            result = sim.retract(plane)
            raw = sim.cloud()
            cloud = fixed_size_cloud(raw, int(n_points), rng).astype(np.float32)
            out.append(TrainingExample(
                primitive=sim.scene.primitive,
                seed=int(seed),
                cloud=cloud,
                cloud_points_raw=int(raw.shape[0]),
                query_points=sim.query_points.copy(),
                labels=sim.labels(),
                truth=sim.truth(),
                plane=plane.as_tuple(),
                q_star_index=q_star,
                plane_family=family,
                retraction=r,
                inverted_elements=result.inverted_elements,
                residual_n=result.residual_n,
            ))
        except SimulationError as error:
            out.append(error)
        finally:
            sim.release()
    return out


def make_training_example(
    config: SceneConfig, seed: int, n_points: int = DEFAULT_CLOUD_POINTS, plane_family: str = "centre"
) -> TrainingExample:
    """One random retraction of the random scene ``seed`` (retraction 0 of :func:`make_training_examples`).

    Raises:
        ValueError: bad seed, n_points or plane_family.
        bro_console.sim.errors.SimulationError: the retraction solve failed.
    """
    (example,) = make_training_examples(config, seed, n_points, plane_family, 1)
    if isinstance(example, SimulationError):
        raise example
    return example
