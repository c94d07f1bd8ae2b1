"""Exposure feedback (issue 21): the judgement, the memory, and which kind of retraction may plan a point."""

import numpy as np
import pytest

from bro_console.core.exposure import (
    ExposureFailure,
    ExposureMemory,
    ExposurePolicy,
    allowed_points,
    blocked,
    feasible,
    judge_exposure,
    kind_for,
    plane_kind,
    repeat_failures,
)
from bro_console.core.retraction import RetractionPlane, plan_retraction

CENTRE = np.array([0.0, 0.0])


def grid(spacing=0.005, half=0.04):
    xs = np.arange(-half, half + 1e-9, spacing)
    x, y = np.meshgrid(xs, xs)
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def nearest(points, xy):
    return int(np.argmin(np.hypot(*(points[:, :2] - np.asarray(xy)).T)))


def test_judgement_is_the_occlusion_mask_at_q_star():
    p_occluded = np.array([0.0, 0.5, 0.51, 1.0])
    assert [judge_exposure(p_occluded, i) for i in range(4)] == [True, True, False, False]
    with pytest.raises(ValueError, match="not an index"):
        judge_exposure(p_occluded, 4)


def test_plane_kind_tells_centre_half_planes_from_free_offsets():
    centre = np.array([0.01, -0.02])
    through = RetractionPlane.from_angle(0.3, float(np.dot([np.cos(0.3), np.sin(0.3)], centre)))
    assert plane_kind(through, centre) == "centre"
    assert plane_kind(RetractionPlane.from_angle(0.3, through.offset + 0.004), centre) == "free"


def test_memory_forgets_failures_after_memory_steps_and_round_trips():
    memory = ExposureMemory().after(ExposureFailure(7, "centre", 2), 3, memory_steps=2)
    memory = memory.after(ExposureFailure(9, "free", 3), 4, memory_steps=2)
    assert [f.q_star_index for f in memory.failures] == [7, 9]
    assert [f.q_star_index for f in memory.after(None, 5, memory_steps=2).failures] == [9]
    assert ExposureMemory.from_array(memory.as_array()) == memory
    assert memory.as_array().dtype == np.int64 and memory.as_array().shape == (2, 3)


def test_blocked_points_are_those_within_the_radius_of_a_failure_of_that_kind():
    points = grid()
    q = nearest(points, (0.02, 0.0))
    memory = ExposureMemory((ExposureFailure(q, "centre", 0),))
    block = blocked(points, memory, ExposurePolicy("tabu", radius_m=0.01))
    distance = np.hypot(*(points[:, :2] - points[q, :2]).T)
    np.testing.assert_array_equal(block["centre"], distance <= 0.01)
    assert not block["free"].any()


def test_margin_policy_plans_near_centre_points_with_free_planes_and_falls_back_after_a_failure():
    points = grid()
    policy = ExposurePolicy("margin", margin_m=0.02)
    near, far = nearest(points, (0.01, 0.0)), nearest(points, (0.03, 0.0))
    assert not feasible(points, "centre", policy, CENTRE)[near] and feasible(points, "centre", policy, CENTRE)[far]
    empty = ExposureMemory()
    assert kind_for(points, near, empty, policy, CENTRE) == "free"
    assert kind_for(points, far, empty, policy, CENTRE) == "centre"
    after_centre = ExposureMemory((ExposureFailure(far, "centre", 1),))
    assert kind_for(points, far, after_centre, policy, CENTRE) == "free"
    assert allowed_points(points, after_centre, policy, CENTRE)[far]
    after_both = ExposureMemory((*after_centre.failures, ExposureFailure(far, "free", 2)))
    assert not allowed_points(points, after_both, policy, CENTRE)[far]
    # A plane of the kind chosen keeps q* the margin inside its lifted side.
    plan = plan_retraction(points, np.full(len(points), 0.3), far, 300, np.random.default_rng(0),
                           clearance_m=policy.clearance_m, family="free", centre=CENTRE)
    assert plan.plane.signed_distance(points[far]) >= policy.margin_m - 1e-12


def test_tabu_policy_sets_failed_points_aside_and_none_ignores_the_memory():
    points = grid()
    q = nearest(points, (0.02, 0.01))
    memory = ExposureMemory((ExposureFailure(q, "centre", 0),))
    assert not allowed_points(points, memory, ExposurePolicy("tabu"), CENTRE)[q]
    assert allowed_points(points, memory, ExposurePolicy("none"), CENTRE).all()
    assert ExposurePolicy("none").clearance_m == ExposurePolicy("tabu").clearance_m == 0.005


@pytest.mark.parametrize("name", ["tabu", "margin"])
def test_a_repeated_target_is_set_aside_whatever_the_judgement(name):
    """Two retractions in a row at one point (within the radius) count as a failure of every kind, so no
    policy with feedback proposes it a third time in a row; a target 1.5 radii away is no repeat."""
    points, policy = grid(), ExposurePolicy(name)
    a, beside, away = (nearest(points, xy) for xy in ((0.03, 0.01), (0.035, 0.01), (0.03, 0.025)))
    assert repeat_failures(points, a, None, 3, policy) == () and repeat_failures(points, away, a, 3, policy) == ()
    repeats = repeat_failures(points, beside, a, 3, policy)
    assert {(f.q_star_index, f.step) for f in repeats} == {(beside, 3)} and {f.kind for f in repeats} == set(policy.kinds)
    assert allowed_points(points, ExposureMemory(), policy, CENTRE)[beside]
    memory = ExposureMemory().after(None, 4, policy.memory_steps, repeats)
    assert not allowed_points(points, memory, policy, CENTRE)[beside]  # the third time in a row: set aside
    assert not allowed_points(points, memory, policy, CENTRE)[a]  # and its neighbours within the radius
    assert allowed_points(points, memory.after(None, 4 + policy.memory_steps, policy.memory_steps), policy,
                          CENTRE)[beside]  # forgotten after memory_steps
    judged = ExposureFailure(beside, policy.kinds[0], 3)  # judged not exposed as well: remembered once
    assert ExposureMemory().after(judged, 4, 5, repeats).failures.count(judged) == 1


def test_the_paper_loop_counts_no_repeats():
    points = grid()
    a = nearest(points, (0.03, 0.01))
    assert repeat_failures(points, a, a, 3, ExposurePolicy("none")) == ()


def test_when_every_point_is_set_aside_the_memory_yields():
    points = grid(spacing=0.01, half=0.01)
    memory = ExposureMemory(tuple(ExposureFailure(i, "centre", 0) for i in range(len(points))))
    assert allowed_points(points, memory, ExposurePolicy("tabu", radius_m=0.0), CENTRE).all()


def test_bad_policy_is_refused():
    with pytest.raises(ValueError, match="exposure policy"):
        ExposurePolicy("sometimes")
    with pytest.raises(ValueError, match="margin_m"):
        ExposurePolicy("margin", margin_m=0.0)
