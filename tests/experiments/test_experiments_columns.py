"""The issue-16 columns of steps.csv on a hand-made step record, checked against independent computations
(sklearn's average precision, the argmax written out by hand), and old results folders still read;
experiment.json pins the weights file's sha256."""

import json
import math
from dataclasses import asdict
from types import SimpleNamespace

import numpy as np
import pytest
from sklearn.metrics import average_precision_score

from bro_console.experiments.analysis import Study
from bro_console.experiments.config import ExperimentConfig
from bro_console.experiments.results_io import pin_study
from bro_console.experiments.trial import TrialResult, carried_row, step_row, upgrade_row

# Eight query points; classes (not attached, attached, occluded).
TRUTH = np.array([1, 1, 0, 0, 1, 0, 0, 1])
VISIBLE = np.array([1, 1, 1, 1, 1, 1, 0, 0], bool)  # the classifier's non-occluded points
TRUTH_VISIBLE = np.array([1, 0, 1, 1, 1, 1, 1, 1], bool)  # ray cast
MU_F = np.array([0.9, 0.2, 0.3, 0.1, 0.6, 0.7, 0.05, 0.4])


def _member(attached: list[float], occluded: list[float]) -> np.ndarray:
    attached, occluded = np.array(attached), np.array(occluded)
    return np.stack([1.0 - attached - occluded, attached, occluded], axis=1)


# Two members that disagree on point 2: member 0 says attached at 0.55, member 1 not attached at 0.9.
# Their mean p(attached) there is 0.30 < mean p(not attached) 0.65, so the ensemble's class is "not
# attached" although one of two members (a tied vote) says attached. Point 4: both members' p(attached)
# 0.45 loses to p(not attached) 0.5 -> not attached, though p(attached) is high for the soft score.
PROBABILITIES = np.stack([
    _member([0.8, 0.3, 0.55, 0.1, 0.45, 0.6, 0.2, 0.1], [0.1, 0.0, 0.0, 0.0, 0.05, 0.0, 0.7, 0.8]),
    _member([0.7, 0.1, 0.05, 0.2, 0.45, 0.6, 0.2, 0.3], [0.0, 0.1, 0.05, 0.0, 0.05, 0.0, 0.7, 0.6]),
])


def _record(probabilities=PROBABILITIES, q_star=3, accuracy=0.5, any_disc=0.75, candidates=(0, 4), index=2):
    return SimpleNamespace(
        index=index, probabilities=probabilities, mu_f=MU_F, truth=TRUTH, visible=VISIBLE,
        truth_visible=TRUTH_VISIBLE,
        metrics=SimpleNamespace(auprc=0.5, discs_left=2, incision_accuracy=accuracy,
                                incision_accuracy_any_disc=any_disc),
        proposal=SimpleNamespace(acquisition_index=q_star, incision_indices=np.array(candidates, np.int64)),
        total_seconds=1.5, executed=SimpleNamespace(q_star_index=6), q_star_exposed=True,
    )


def _ap(mask: np.ndarray, scores: np.ndarray) -> float:
    return float(average_precision_score(TRUTH[mask], scores[mask]))


def test_new_columns_match_independent_computations(tiny_config):
    unit = tiny_config.units()[0]
    row = step_row(unit, _record())
    # The retraction's q* (point 6): judged exposed by the loop, seen by the ray cast too.
    assert (row.retraction_q_star, row.q_star_exposed, row.q_star_exposed_truth) == (6, 1, int(TRUTH_VISIBLE[6]))
    mean = PROBABILITIES.mean(axis=0)
    hard = np.array([1, 0, 0, 0, 0, 1, 0, 0], float)  # argmax of ``mean`` per point, written out
    assert np.array_equal((mean.argmax(axis=1) == 1).astype(float), hard)
    assert row.auprc_raw == pytest.approx(_ap(VISIBLE, hard), abs=1e-12)
    assert row.auprc_raw_truth == pytest.approx(_ap(TRUTH_VISIBLE, hard), abs=1e-12)
    assert row.auprc_raw_soft == pytest.approx(_ap(VISIBLE, mean[:, 1]), abs=1e-12)
    assert row.auprc_raw_soft_truth == pytest.approx(_ap(TRUTH_VISIBLE, mean[:, 1]), abs=1e-12)
    assert row.auprc_visible == pytest.approx(_ap(VISIBLE, MU_F), abs=1e-12)
    assert row.auprc_visible_truth == pytest.approx(_ap(TRUTH_VISIBLE, MU_F), abs=1e-12)
    # A 0 / 1 score: precision 1/2 at score 1 (points 0, 5) reaching recall 1/3, then base rate 3/6.
    assert row.auprc_raw == pytest.approx(0.5 * 1 / 3 + 0.5 * 2 / 3)
    assert (row.incision_accuracy, row.incision_accuracy_any_disc, row.incision_candidates) == (0.5, 0.75, 2)
    assert (row.q_star, row.step, row.visible_points, row.carried) == (3, 2, 6, 0)


def test_single_member_hard_label_is_its_own_class_and_undefined_subsets_are_nan(tiny_config):
    unit = tiny_config.units()[0]
    single = PROBABILITIES[:1]
    row = step_row(unit, _record(probabilities=single, q_star=None, accuracy=None, any_disc=None, candidates=()))
    own_class = (single[0].argmax(axis=1) == 1).astype(float)  # member 0 says attached at 0, 2, 5
    assert row.auprc_raw == pytest.approx(_ap(VISIBLE, own_class), abs=1e-12)
    assert row.q_star == -1 and math.isnan(row.incision_accuracy) and math.isnan(row.incision_accuracy_any_disc)
    nothing_visible = _record()
    nothing_visible.truth_visible = np.zeros(8, bool)
    row = step_row(unit, nothing_visible)
    assert math.isnan(row.auprc_visible_truth) and math.isnan(row.auprc_raw_truth)
    carried = carried_row(unit, 5)
    assert (carried.auprc_raw_soft, carried.auprc_visible_truth, carried.auprc_raw_truth, carried.q_star) == (1, 1, 1, -1)


def test_noise_summaries_and_any_disc_accuracy_pool_over_running_steps(tiny_config):
    unit = tiny_config.units()[0]
    rows = [step_row(unit, _record(index=0)),
            step_row(unit, _record(accuracy=1.0, any_disc=1.0, candidates=(1, 2, 3), index=1))]
    rows += [carried_row(unit, 2)]
    study = Study(rows, 3, {(unit.scene, unit.trial, unit.method)})
    values = lambda metric: study.trial_values(unit.scene, unit.method, metric)[unit.trial]
    assert values("raw_visible") == pytest.approx(rows[0].auprc_raw)  # the carried 1.0 stays out
    assert values("raw_soft_truth") == pytest.approx(rows[0].auprc_raw_soft_truth)
    assert values("incision_accuracy") == pytest.approx((0.5 * 2 + 1.0 * 3) / 5)
    assert values("incision_accuracy_any_disc") == pytest.approx((0.75 * 2 + 1.0 * 3) / 5)


def test_experiment_json_pins_the_weights_sha256(tmp_path):
    import hashlib

    from bro_console.experiments.config import ClassifierSource
    from bro_console.perception.ensemble import SHIPPED_PATH

    weights = tmp_path / "w.pt"
    weights.write_bytes(b"first weights")
    pin_study(tmp_path / "a", ExperimentConfig(trials=2), ClassifierSource(str(weights)))
    pinned = json.loads((tmp_path / "a" / "experiment.json").read_text())["classifier"]
    assert pinned == {"weights": str(weights), "untrained_members": None,
                      "sha256": hashlib.sha256(b"first weights").hexdigest()}
    pin_study(tmp_path / "a", ExperimentConfig(trials=2), ClassifierSource(str(weights)))  # same file: resumes
    weights.write_bytes(b"other weights")
    with pytest.raises(ValueError, match="different study"):
        pin_study(tmp_path / "a", ExperimentConfig(trials=2), ClassifierSource(str(weights)))
    pin_study(tmp_path / "b", ExperimentConfig(trials=2), ClassifierSource())
    shipped = json.loads((tmp_path / "b" / "experiment.json").read_text())["classifier"]["sha256"]
    assert shipped == hashlib.sha256(SHIPPED_PATH.read_bytes()).hexdigest()


def test_an_old_results_folder_still_loads(tmp_path, untrained):
    old = ExperimentConfig(trials=2, plane_family="free").to_json()
    del old["plane_family"]  # written before the field existed, with free-offset planes
    (tmp_path / "experiment.json").write_text(json.dumps(
        {"config": old, "classifier": {"weights": None, "untrained_members": 3}}))
    assert ExperimentConfig.from_json(old).plane_family == "free"
    pin_study(tmp_path, ExperimentConfig(trials=2, plane_family="free"), untrained)
    with pytest.raises(ValueError, match="different study"):
        pin_study(tmp_path, ExperimentConfig(trials=2), untrained)  # today's default: centre planes
    new = asdict(carried_row(ExperimentConfig().units()[0], 0))
    stored = {k: v for k, v in new.items() if k not in ("auprc_raw_soft", "auprc_visible_truth", "auprc_raw_truth",
                                                        "auprc_raw_soft_truth", "incision_accuracy_any_disc", "q_star")}
    stored["auprc_raw"] = 0.25  # the old column was the soft score
    result = TrialResult.from_json({"key": "box-000-ei", "status": "ok", "error": "", "wall_s": 1.0, "rows": [stored]})
    row = result.rows[0]
    assert row.auprc_raw_soft == 0.25 and math.isnan(row.auprc_raw) and math.isnan(row.auprc_raw_truth)
    assert upgrade_row(new) is new
