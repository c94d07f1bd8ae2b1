"""Incision rule on hand-built maps, the retraction planner, goal shape and metrics (vs sklearn)."""

import numpy as np
import pytest
from sklearn.metrics import average_precision_score

from bro_console.core.incision import REAL_WORLD, SIMULATION, candidates_with_rule, incision_candidates
from bro_console.core.metrics import auprc, incision_accuracy
from bro_console.core.retraction import (
    RetractionPlane,
    goal_shape,
    plan_retraction,
    retraction_cost,
    sample_retraction_planes,
)


def grid(n, spacing=0.005):
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)


# ------------------------------------------------------------------ incision
def test_incision_rule_on_a_hand_built_blob():
    q = grid(10)
    p = np.full(100, 0.1)
    blob = np.linalg.norm(q - [0.02, 0.02], axis=1) <= 0.0101  # a disc of 13 points around (4, 4)
    p[blob] = 0.95
    visible = np.ones(100, dtype=bool)
    mask = incision_candidates(q, p, visible)
    centre = 4 * 10 + 4
    assert mask[centre]
    assert not mask[0] and not mask[99]
    # Every candidate is next to the blob, and a hidden centre is never a candidate.
    assert np.all(np.linalg.norm(q[mask] - [0.02, 0.02], axis=1) < 0.016)
    visible[centre] = False
    assert not incision_candidates(q, p, visible)[centre]


def test_incision_counts_exactly_half():
    q = np.c_[np.arange(15) * 0.005, np.zeros(15)]
    visible = np.ones(15, dtype=bool)
    for confident, expected in ((7, False), (8, True)):
        p = np.zeros(15)
        p[:confident] = 0.95
        assert incision_candidates(q, p, visible, k=15)[0] == expected


def test_presets_and_real_world_rule_is_looser():
    assert (SIMULATION.threshold, SIMULATION.fraction, SIMULATION.k) == (0.9, 0.5, 15)
    assert (REAL_WORLD.threshold, REAL_WORLD.fraction) == (0.83, 0.41)
    q = np.c_[np.arange(15) * 0.005, np.zeros(15)]
    p = np.r_[np.full(7, 0.85), np.zeros(8)]
    visible = np.ones(15, dtype=bool)
    assert not candidates_with_rule(q, p, visible, SIMULATION)[0]
    assert candidates_with_rule(q, p, visible, REAL_WORLD)[0]


def test_incision_bad_input():
    with pytest.raises(ValueError, match="p_attached and visible"):
        incision_candidates(grid(3), np.zeros(8), np.ones(9, bool))


# ------------------------------------------------------------------ planner
def test_free_planner_always_lifts_q_star_strictly():
    q = grid(20)
    rng = np.random.default_rng(0)
    p = rng.uniform(size=400)
    for seed in range(20):
        q_star = int(np.random.default_rng(seed).integers(400))
        plan = plan_retraction(q, p, q_star, n_samples=300, rng=np.random.default_rng(seed), family="free")
        assert plan.lifted_mask[q_star]
        assert plan.plane.signed_distance(q[q_star : q_star + 1])[0] >= 0.005 - 1e-12
        np.testing.assert_array_equal(plan.lifted_mask, plan.plane.lifted(q))
        assert plan.cost == pytest.approx(p[plan.lifted_mask].sum())


def test_planner_is_the_best_sampled_plane_and_deterministic():
    q = grid(15)
    p = np.random.default_rng(1).uniform(size=225)
    for family in ("centre", "free"):
        plan = plan_retraction(q, p, 100, n_samples=500, rng=np.random.default_rng(3), family=family)
        normals, offsets = sample_retraction_planes(q, 100, 500, np.random.default_rng(3), family=family)
        costs = [retraction_cost(q, p, RetractionPlane(tuple(n), c)) for n, c in zip(normals, offsets)]
        assert plan.cost == pytest.approx(min(costs))
        again = plan_retraction(q, p, 100, n_samples=500, rng=np.random.default_rng(3), family=family)
        assert again.plane == plan.plane


def test_centre_planes_pass_through_the_centre_and_lift_q_star():
    q = grid(20) - 0.03  # a grid whose centroid is not the origin
    p = np.random.default_rng(4).uniform(size=400)
    centre = np.array([0.012, -0.004])
    for seed in range(30):
        q_star = int(np.random.default_rng(seed).integers(400))
        plan = plan_retraction(q, p, q_star, n_samples=200, rng=np.random.default_rng(seed), centre=centre)
        assert plan.plane.signed_distance(centre[None])[0] == pytest.approx(0.0, abs=1e-15)
        distance = np.linalg.norm(q[q_star] - centre)
        clearance = 0.005 if distance > 0.005 else 0.0  # relaxed only when q* is that close to the centre
        assert plan.plane.signed_distance(q[q_star : q_star + 1])[0] >= clearance - 1e-12
        assert plan.lifted_mask[q_star]
    # Default centre: the centroid of the query points; every candidate goes through it.
    normals, offsets = sample_retraction_planes(q, 7, 100, np.random.default_rng(0))
    np.testing.assert_allclose(offsets, normals @ q.mean(axis=0), atol=1e-15)


def test_centre_plane_directions_fill_the_feasible_arc():
    q = grid(20)
    centre = q.mean(axis=0)
    q_star = int(np.argmin(np.linalg.norm(q - (centre + [0.02, 0.0]), axis=1)))
    d = q[q_star] - centre
    normals, _ = sample_retraction_planes(q, q_star, 20000, np.random.default_rng(1), centre=centre)
    projection = normals @ d
    half_width = np.arccos(0.005 / np.linalg.norm(d))
    angles = np.arctan2(normals[:, 1], normals[:, 0]) - np.arctan2(d[1], d[0])
    angles = (angles + np.pi) % (2 * np.pi) - np.pi
    assert projection.min() >= 0.005 - 1e-12  # every candidate lifts q* with the clearance ...
    assert abs(angles).max() == pytest.approx(half_width, abs=1e-3)  # ... and the whole arc is used
    counts, _ = np.histogram(angles, bins=10, range=(-half_width, half_width))
    assert counts.min() > 0.8 * counts.mean()  # uniform on it


def test_centre_plane_lifts_about_half_the_tissue():
    q = grid(30)
    p = np.zeros(900)
    fractions = [plan_retraction(q, p, int(s * 29), n_samples=50, rng=np.random.default_rng(s)).lifted_mask.mean()
                 for s in range(1, 30)]
    assert 0.4 < np.mean(fractions) < 0.6


def test_unknown_plane_family_is_refused():
    with pytest.raises(ValueError, match="plane family"):
        plan_retraction(grid(5), np.zeros(25), 3, family="offset")
    with pytest.raises(ValueError, match="centre"):
        plan_retraction(grid(5), np.zeros(25), 3, centre=np.array([np.nan, 0.0]))


def test_planner_avoids_attached_tissue():
    q = grid(20)
    p = np.where(q[:, 0] > 0.06, 0.95, 0.02)  # right half attached
    q_star = int(np.argmin(np.linalg.norm(q - [0.03, 0.05], axis=1)))
    plan = plan_retraction(q, p, q_star, rng=np.random.default_rng(0))
    assert plan.lifted_mask[q_star]
    assert p[plan.lifted_mask].max() < 0.5  # lifts nothing attached


def test_goal_shape_rotates_about_the_hinge():
    plane = RetractionPlane((1.0, 0.0), 0.02)
    pts = np.array([[0.05, 0.01, 0.0], [0.03, 0.0, 0.01], [0.0, 0.0, 0.0]])
    out = goal_shape(pts, plane)
    np.testing.assert_allclose(out[0], [0.02, 0.01, 0.03], atol=1e-15)  # d = 0.03 -> height 0.03 at the hinge
    np.testing.assert_allclose(out[1], [0.01, 0.0, 0.01], atol=1e-15)  # (d, z) = (0.01, 0.01) -> (-0.01, 0.01)
    np.testing.assert_array_equal(out[2], pts[2])  # the unlifted side stays
    # Rigid on the lifted side: pairwise distances are kept.
    lifted = np.random.default_rng(0).uniform([0.02, -0.05, 0], [0.1, 0.05, 0.015], (30, 3))
    moved = goal_shape(lifted, RetractionPlane.from_angle(0.3, 0.0), angle=1.1)
    d0 = np.linalg.norm(lifted[:, None] - lifted[None], axis=2)
    d1 = np.linalg.norm(moved[:, None] - moved[None], axis=2)
    np.testing.assert_allclose(d0, d1, atol=1e-12)


def test_plane_validation():
    with pytest.raises(ValueError, match="unit vector"):
        RetractionPlane((2.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="q_star_index"):
        plan_retraction(grid(3), np.zeros(9), 9)


# ------------------------------------------------------------------ metrics
def test_auprc_equals_sklearn_including_ties():
    rng = np.random.default_rng(0)
    for trial in range(30):
        n = int(rng.integers(5, 200))
        y = (rng.random(n) < rng.uniform(0.05, 0.6)).astype(int)
        if y.sum() == 0:
            y[0] = 1
        scores = rng.random(n)
        if trial % 3 == 0:
            scores = np.round(scores, 1)  # many ties
        assert auprc(y, scores) == pytest.approx(average_precision_score(y, scores), abs=1e-12)


def test_auprc_is_one_when_nothing_is_attached():
    assert auprc(np.zeros(10, dtype=int), np.random.default_rng(0).random(10)) == 1.0


def test_incision_accuracy():
    centres = np.array([[0.0, 0.0], [0.05, 0.0]])
    radii = np.array([0.01, 0.005])
    points = np.array([[0.0, 0.014], [0.0, 0.016], [0.059, 0.0], [0.03, 0.03]])
    assert incision_accuracy(points, centres, radii) == pytest.approx(0.5)
    assert incision_accuracy(points, centres, radii, margin=0.0) == 0.0
    assert np.isnan(incision_accuracy(np.zeros((0, 2)), centres, radii))
