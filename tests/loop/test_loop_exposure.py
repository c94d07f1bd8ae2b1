"""Exposure feedback in the loop (issue 21): a point the retraction cannot expose is recorded as not
exposed and is not proposed again with a kind of plane that failed (or cannot succeed) there."""

import numpy as np
import pytest

from bro_console.core.exposure import plane_kind
from bro_console.core.retraction import RetractionPlane
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

BLIND_RADIUS_M = 0.015


class CentreBlindClassifier:
    """A scene where nothing near the tissue centre can be seen: every query point within 15 mm of the
    grid's centre is "occluded", every other one "not attached". No centre half-plane lifts such a point
    by more than its distance to the centre, so none can lift it clear of the fold; the loop must learn
    that from its own observations."""

    def predict_proba(self, cloud: np.ndarray, query_points: np.ndarray) -> np.ndarray:
        near = np.hypot(*(query_points[:, :2] - query_points[:, :2].mean(axis=0)).T) < BLIND_RADIUS_M
        probs = np.where(near[:, None], [0.0, 0.0, 1.0], [0.9, 0.1, 0.0])
        return probs[None, :, :]


def run(tiny_scene, tmp_path, policy):
    settings = LoopSettings(max_steps=5, mc_samples=50, plane_samples=100, seed=3, exposure_policy=policy)
    store = SessionStore(tmp_path / f"{policy}.db")
    loop = simulated_loop(tiny_scene, 2, settings, store=store, classifier=CentreBlindClassifier())
    records = loop.run()
    return loop, records, store


def attempts(loop, records):
    """(q*, kind, exposed) of each executed retraction."""
    return [(r.executed.q_star_index, plane_kind(RetractionPlane.from_coefficients(*r.executed.plane), loop.tissue_centre),
             r.q_star_exposed) for r in records]


def test_a_point_the_retraction_cannot_expose_is_not_proposed_again_with_a_failed_kind(tiny_scene, tmp_path):
    loop, records, store = run(tiny_scene, tmp_path, "margin")
    q = loop.query_points
    tried = attempts(loop, records)
    blind = [i for i, (index, _, _) in enumerate(tried) if np.hypot(*(q[index, :2] - q[:, :2].mean(axis=0))) < BLIND_RADIUS_M]
    assert blind, f"the acquisition never chose a point of the blind centre: {tried}"
    first = blind[0]
    assert tried[first][2] is False  # the record of the first attempt says q* was not exposed
    assert store.step(loop.session_id, records[first].index).q_star_exposed is False
    margin = loop.settings.exposure.margin_m
    for i, (index, kind, _) in enumerate(tried):
        if kind == "centre":  # a centre half-plane is used only where it can lift q* by the margin
            assert np.hypot(*(q[index, :2] - loop.tissue_centre)) >= margin - 1e-9
        failed_before = {(tried[j][1]) for j in range(i) if not tried[j][2] and i - j <= loop.settings.exposure_memory_steps
                         and np.hypot(*(q[index, :2] - q[tried[j][0], :2])) <= loop.settings.exposure_radius_m}
        assert kind not in failed_before, f"step {i} retried q* {index} with a {kind} plane that failed there: {tried}"
    failures = records[first].exposure_failures
    assert failures is not None and tried[first][0] in failures[:, 0]


def test_the_paper_loop_records_the_failure_and_proposes_the_point_again(tiny_scene, tmp_path):
    """The contrast (policy "none", the paper's loop): the failure is recorded, nothing acts on it."""
    loop, records, _ = run(tiny_scene, tmp_path, "none")
    tried = attempts(loop, records)
    failed = [(index, kind) for index, kind, exposed in tried if exposed is False]
    assert failed and all(kind == "centre" for _, kind in failed)
    assert len({index for index, _ in failed}) < len(failed), f"the paper's loop did not repeat a failed q*: {tried}"


@pytest.mark.parametrize("policy", ["none", "tabu", "margin"])
def test_every_executed_retraction_has_an_exposure_judgement(tiny_scene, tmp_path, policy, untrained_ensemble):
    settings = LoopSettings(max_steps=2, mc_samples=50, plane_samples=100, seed=3, exposure_policy=policy)
    records = simulated_loop(tiny_scene, 2, settings, classifier=untrained_ensemble).run()
    for r in records:
        expected = bool(r.probabilities.mean(axis=0)[r.executed.q_star_index, 2] <= 0.5)
        assert r.q_star_exposed is expected


class SeesAnAttachedSpotClassifier:
    """Every query point visible (every retraction is judged to expose its q*), "attached" within 10 mm of
    a spot 20 mm from the grid's centre and "not attached" elsewhere, whatever the retraction did: the map
    keeps ranking the spot first, as when the ensemble deems q* visible under the fold."""

    def predict_proba(self, cloud: np.ndarray, query_points: np.ndarray) -> np.ndarray:
        spot = query_points[:, :2].mean(axis=0) + [0.02, 0.0]
        near = np.hypot(*(query_points[:, :2] - spot).T) < 0.01
        probs = np.where(near[:, None], [0.05, 0.9, 0.05], [0.9, 0.05, 0.05])
        return probs[None, :, :]


def longest_run_at_one_point(loop, records) -> int:
    """The most consecutive executed retractions whose q* lie within the policy's radius of each other."""
    q, radius = loop.query_points[:, :2], loop.settings.exposure.radius_m
    targets = [r.executed.q_star_index for r in records]
    longest = run_length = 1
    for previous, current in zip(targets, targets[1:]):
        run_length = run_length + 1 if np.hypot(*(q[current] - q[previous])) <= radius else 1
        longest = max(longest, run_length)
    return longest


@pytest.mark.parametrize("policy, most", [("margin", 2), ("tabu", 2)])
def test_a_point_judged_exposed_is_not_targeted_a_third_time_in_a_row(tiny_scene, policy, most):
    settings = LoopSettings(max_steps=7, mc_samples=50, plane_samples=100, seed=3, exposure_policy=policy,
                            confirm_empty_incisions=False)
    loop = simulated_loop(tiny_scene, 2, settings, classifier=SeesAnAttachedSpotClassifier())
    records = loop.run()
    assert len(records) >= 5 and all(r.q_star_exposed for r in records[1:])
    assert longest_run_at_one_point(loop, records[1:]) <= most, [r.executed.q_star_index for r in records]


def test_the_paper_loop_targets_the_spot_again_and_again(tiny_scene):
    """The contrast: without feedback the same map keeps the same q* (what the rule above prevents)."""
    settings = LoopSettings(max_steps=7, mc_samples=50, plane_samples=100, seed=3, exposure_policy="none",
                            confirm_empty_incisions=False)
    loop = simulated_loop(tiny_scene, 2, settings, classifier=SeesAnAttachedSpotClassifier())
    records = loop.run()
    assert longest_run_at_one_point(loop, records[1:]) >= 3, [r.executed.q_star_index for r in records]
