"""Retraction mechanics, incision and the SimulatedDissection object (issue 3, Must show)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bro_console.core.retraction import RetractionPlane, goal_shape, plan_retraction
from bro_console.sim.config import PRIMITIVES, SceneConfig, load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.mechanics import grasp_region, top_surface_nodes


def _with_discs(name: str, count: int) -> SceneConfig:
    config = load_scene_config(name)
    return replace(config, discs=replace(config.discs, count_min=count, count_max=count))


def _check_retraction(sim: SimulatedDissection, plane: RetractionPlane) -> None:
    result = sim.retract(plane)
    tol = sim.scene.config.mechanics.tolerance_n
    assert result.inverted_elements == 0
    assert result.residual_n <= tol
    # Disc nodes stay on the surface where they were pinned (within 0.1 mm).
    pinned = sim.mechanics.pinned_disc_nodes()
    assert result.max_pin_drift_m <= 1e-4
    assert np.all(np.abs(result.positions[pinned] - sim.scene.mesh.nodes[pinned]) <= 1e-4)
    # The grasped patch reaches the commanded pose: the goal shape of its rest positions about the fold line,
    # one tissue thickness behind the plane's line.
    setback = sim.scene.config.mechanics.fold_setback_thicknesses * sim.scene.thickness_m
    assert result.fold.normal == plane.normal and result.fold.offset == pytest.approx(plane.offset - setback)
    commanded = goal_shape(sim.scene.mesh.nodes[result.grasp_nodes], result.fold, np.pi / 2)
    assert np.allclose(result.grasp_targets, commanded)
    assert result.grasp_error_m <= 1e-9
    assert len(result.frames) in (sim.scene.config.mechanics.load_steps, 2 * sim.scene.config.mechanics.load_steps)
    assert np.array_equal(result.frames[-1], result.positions)
    assert np.all(np.isfinite(result.positions))


def _planned_plane(sim: SimulatedDissection, seed: int) -> tuple[RetractionPlane, int]:
    rng = np.random.default_rng([seed, 2])
    q_star = int(rng.choice(np.flatnonzero(sim.scene.in_footprint(sim.query_points))))
    return plan_retraction(sim.query_points, sim.truth().astype(float), q_star, rng=rng).plane, q_star


@pytest.mark.parametrize("name", PRIMITIVES)
@pytest.mark.parametrize("which", ["one", "max"])
def test_one_and_max_discs_simulate_cleanly(name: str, which: str) -> None:
    config = load_scene_config(name)
    count = 1 if which == "one" else config.discs.count_max
    sim = SimulatedDissection.sample(_with_discs(name, count), 7)
    assert sim.discs_left == count
    plane, _ = _planned_plane(sim, 7)
    _check_retraction(sim, plane)


def test_retraction_that_lifts_a_disc_stretches_but_holds_the_pins() -> None:
    sim = SimulatedDissection.sample(_with_discs("box", 3), 1)
    disc = sim.scene.discs[0]
    # Hinge 3 cm before the disc centre: the disc lies on the lifted side.
    plane = RetractionPlane((1.0, 0.0), float(disc.centre[0]) - 0.03)
    _check_retraction(sim, plane)
    held = sim.positions[disc.node_indices]
    assert np.allclose(held, sim.scene.mesh.nodes[disc.node_indices])


def test_grasp_band_is_the_far_edge_of_the_lifted_top() -> None:
    sim = SimulatedDissection.sample(load_scene_config("box"), 3)
    mesh = sim.scene.mesh
    plane = RetractionPlane((0.0, 1.0), 0.0)
    grasp = grasp_region(mesh, plane, 0.01)
    top = top_surface_nodes(mesh)
    assert set(grasp.tolist()) <= set(top.tolist())
    assert np.allclose(mesh.nodes[top, 2], sim.scene.thickness_m)
    d = plane.signed_distance(mesh.nodes)
    assert d[grasp].min() >= d[top].max() - 0.01 and grasp.size >= 3
    with pytest.raises(ValueError, match="lifts no tissue"):
        grasp_region(mesh, RetractionPlane((0.0, 1.0), 0.5), 0.01)


def test_release_returns_to_rest_and_steps_repeat_identically() -> None:
    sim = SimulatedDissection.sample(load_scene_config("cylinder"), 4)
    plane = RetractionPlane((0.0, -1.0), 0.01)
    rest_cloud = sim.cloud()
    first = sim.retract(plane).positions.copy()
    assert not np.allclose(first, sim.scene.mesh.nodes)
    sim.release()
    assert np.array_equal(sim.positions, sim.scene.mesh.nodes)
    assert np.array_equal(sim.cloud(), rest_cloud)
    assert np.array_equal(sim.retract(plane).positions, first)


def test_incision_removes_exactly_the_hit_discs() -> None:
    sim = SimulatedDissection.sample(_with_discs("box", 4), 2)
    discs = sim.scene.discs
    with pytest.raises(ValueError, match="candidate_points"):
        sim.incise(np.ones((2, 4)))
    no_cut = sim.incise(np.zeros((0, 3)))
    assert no_cut.removed == () and np.isnan(no_cut.accuracy) and sim.discs_left == 4
    # A candidate 1 mm inside disc 1's radius removes disc 1 (and any other disc whose plain radius holds
    # it); a candidate far outside the tissue hits nothing.
    direction = np.array([1.0, 0.0])
    near = discs[1].centre + (discs[1].radius_m - 0.001) * direction
    far = np.array([1.0, 1.0])
    expected = {i for i, d in enumerate(discs) if np.linalg.norm(near - d.centre) <= d.radius_m}
    assert 1 in expected
    before = set(sim.mechanics.pinned_disc_nodes().tolist())
    cut = sim.incise(np.array([near, far]))
    assert set(cut.removed) == expected
    assert set(cut.remaining) == set(range(4)) - expected
    assert cut.accuracy == pytest.approx(0.5) and cut.n_candidates == 2
    assert sim.discs_left == 4 - len(expected)
    remaining_nodes = set(np.concatenate([discs[i].node_indices for i in cut.remaining]).tolist()) if cut.remaining else set()
    assert set(sim.mechanics.pinned_disc_nodes().tolist()) == remaining_nodes <= before
    truth = sim.truth()
    for i in expected:
        if not any(np.isin(discs[i].point_indices, discs[j].point_indices).any() for j in cut.remaining):
            assert truth[discs[i].point_indices].sum() == 0
    # A candidate 4 mm outside a remaining disc (inside the 5 mm reporting margin) removes nothing, yet
    # counts as accurate: the margin is for reporting only.
    if cut.remaining:
        j = cut.remaining[0]
        miss = discs[j].centre + (discs[j].radius_m + 0.004) * np.array([0.0, 1.0])
        if all(np.linalg.norm(miss - discs[i].centre) > discs[i].radius_m for i in cut.remaining):
            graze = sim.incise(miss[None])
            assert graze.removed == () and graze.accuracy == 1.0 and graze.accuracy_any_disc == 1.0
    # A candidate on a disc already cut is accurate against the original discs only.
    gone = sorted(expected)[0]
    late = sim.incise(discs[gone].centre[None])
    if not any(np.linalg.norm(discs[gone].centre - discs[i].centre) <= discs[i].radius_m + 0.005 for i in sim.active_discs):
        assert late.accuracy == 0.0 and late.accuracy_any_disc == 1.0 and late.removed == ()
    # Cutting every disc centre ends the dissection.
    sim.incise(np.array([d.centre for d in discs]))
    assert sim.discs_left == 0 and sim.truth().sum() == 0


def test_q_star_visible_after_planned_retraction_handful() -> None:
    visible, eligible = _q_star_visibility(range(8))
    assert eligible >= 12 and visible >= 0.8 * eligible


def _q_star_visibility(seeds: range) -> tuple[int, int]:
    """Over primitives x seeds: retractions planned on the true map whose lifted side holds no disc point,
    and how many of them leave q* visible. One disc per scene: the paper's half-plane retractions of a
    many-disc scene are rarely disc-free."""
    visible = eligible = 0
    for name in PRIMITIVES:
        config = _with_discs(name, 1)
        for seed in seeds:
            sim = SimulatedDissection.sample(config, seed)
            plane, q_star = _planned_plane(sim, seed)
            if sim.truth()[plane.lifted(sim.query_points)].any():
                continue
            eligible += 1
            sim.retract(plane)
            visible += bool(sim.visible()[q_star])
    return visible, eligible


@pytest.mark.slow
def test_q_star_visible_over_50_seeds() -> None:
    visible, eligible = _q_star_visibility(range(50))
    print(f"q* visible in {visible}/{eligible} = {visible / eligible:.3f} of disc-free retractions")
    assert visible >= 0.8 * eligible


@pytest.mark.slow
@pytest.mark.parametrize("name", PRIMITIVES)
@pytest.mark.parametrize("which", ["one", "max"])
def test_one_and_max_discs_over_50_seeds(name: str, which: str) -> None:
    config = load_scene_config(name)
    count = 1 if which == "one" else config.discs.count_max
    for seed in range(50):
        sim = SimulatedDissection.sample(_with_discs(name, count), seed)
        plane, _ = _planned_plane(sim, seed)
        _check_retraction(sim, plane)


def test_twenty_step_dissection_with_the_true_map_removes_every_disc() -> None:
    """Algorithm 1 with an oracle map: retract to expose a random q*, cut where attached points are seen."""
    sim = SimulatedDissection.sample(_with_discs("cylinder", 3), 9)
    rng = np.random.default_rng(0)
    under = np.flatnonzero(sim.scene.in_footprint(sim.query_points))
    for _ in range(20):
        if sim.discs_left == 0:
            break
        truth = sim.truth().astype(float)
        q_star = int(rng.choice(under))
        plane = plan_retraction(sim.query_points, truth, q_star, n_samples=200, rng=rng).plane
        result = sim.retract(plane)
        assert result.inverted_elements == 0 and result.max_pin_drift_m <= 1e-4
        labels = sim.labels()
        sim.release()
        before = sim.discs_left
        cut = sim.incise(sim.query_points[labels == 1])
        assert sim.discs_left == before - len(cut.removed)
        if cut.n_candidates:
            assert cut.accuracy == 1.0
    assert sim.discs_left == 0
