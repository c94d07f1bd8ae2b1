"""The step-0 screen and the issue-21 study computations: stalls, the screen's draws, the unconditional study."""

import math
from dataclasses import replace

import numpy as np
import pytest

from bro_console.experiments.analysis import Study, stall_count
from bro_console.experiments.config import ClassifierSource, ExperimentConfig, TrialUnit
from bro_console.experiments.screen import ScreenEntry, ScreenResult, load_screen, next_batch, run_screen
from bro_console.experiments.screen_report import unconditional_study
from bro_console.experiments.trial import TrialResult, carried_row

SOURCE = ClassifierSource(untrained_members=2)


def test_stall_count_needs_three_unexposed_retractions_at_the_same_point():
    assert stall_count([5, 5, 5], [0, 0, 0]) == 1
    assert stall_count([5, 5, 5, 5, 5, 5], [0] * 6) == 1  # one run, however long
    assert stall_count([5, 5, 7, 5, 5], [0] * 5) == 0  # interrupted by another point
    assert stall_count([5, 5, 5, 5], [0, 1, 0, 0]) == 0  # an exposure ends the run
    assert stall_count([5, 5, 5, 9, 9, 9], [0] * 6) == 2
    assert stall_count([-1, -1, -1], [0, 0, 0]) == 0  # no retraction
    assert stall_count([5, 5, 5], [-1, 0, 0]) == 0  # unknown exposure does not count
    assert stall_count([5, 5], [0, 0], length=2) == 1


def test_next_batch_aims_at_the_missing_eligible_trials_at_the_observed_rate():
    assert next_batch(0, 0, 30, 400) == 38  # nothing seen yet: 25 % more than needed
    assert next_batch(38, 3, 27, 400) == 362  # 3 of 38 eligible: about 342, capped by the limit
    assert next_batch(38, 28, 2, 400) == 4
    assert next_batch(38, 30, 0, 400) == 0 and next_batch(400, 3, 27, 400) == 0


def _row(scene, trial, method, discs_left, auprc, seed=1):
    unit = TrialUnit(scene, trial, method, seed, ExperimentConfig(trials=3, steps=3))
    return replace(carried_row(unit, 0), auprc=auprc, discs_left=discs_left, carried=0)


def test_run_screen_draws_candidates_until_enough_are_eligible_and_resumes(tmp_path):
    config = ExperimentConfig(scenes=("box",), trials=3, steps=5, methods=("ei", "random"))
    ran = []

    def run(units):  # step 0 leaves a disc on every third candidate (the real loop decides in the study)
        for unit in units:
            ran.append(unit.trial)
            yield TrialResult(unit.key, [_row(unit.scene, unit.trial, unit.method, int(unit.trial % 3 == 2), 0.5)])

    screen = run_screen(config, tmp_path, SOURCE, run)
    assert screen.eligible("box", 3) == [2, 5, 8]
    assert screen.candidates_used("box", 3) == 9
    assert len(screen.entries["box"]) >= 9 and ran == sorted(ran)
    before = list(ran)
    again = run_screen(config, tmp_path, SOURCE, run)  # resumed: nothing left to run
    assert ran == before and again.eligible("box", 3) == [2, 5, 8]
    assert load_screen(tmp_path, ("box",), config).entries == screen.entries
    with pytest.raises(ValueError, match="other step-0 settings"):
        run_screen(replace(config, em_iterations=200), tmp_path, SOURCE, run)


def test_the_unconditional_study_carries_trials_finished_at_step_0_identically_for_every_method():
    config = ExperimentConfig(scenes=("box",), trials=2, steps=3, methods=("ei", "random"))
    finished = ScreenEntry(0, _row("box", 0, "random", 0, 0.4))
    eligible = ScreenEntry(1, _row("box", 1, "random", 2, 0.3))
    screen = ScreenResult({"box": (finished, eligible)})
    rows = [replace(_row("box", 1, m, 2 if s < 2 else 0, a), step=s, carried=0)
            for m, auprcs in (("ei", (0.3, 0.9, 1.0)), ("random", (0.3, 0.5, 0.6))) for s, a in enumerate(auprcs)]
    complete = {("box", 1, "ei"), ("box", 1, "random")}
    screened = Study(rows, 3, complete)
    unconditional = unconditional_study(rows, complete, config, screen)
    assert screened.trials("box", "ei") == [1] and unconditional.trials("box", "ei") == [0, 1]
    d_screened = screened.paired("box", "ei", "random", "mean_auprc")
    d_all = unconditional.paired("box", "ei", "random", "mean_auprc")
    assert math.isclose(d_screened.t.mean, (0.3 + 0.9 + 1.0 - 0.3 - 0.5 - 0.6) / 3)
    assert math.isclose(d_all.t.mean, d_screened.t.mean / 2)  # trial 0 adds a difference of exactly 0
    values = unconditional.trial_values("box", "ei", "mean_auprc")
    assert math.isclose(values[0], (0.4 + 1.0 + 1.0) / 3)  # its step-0 row, then carried at 1.0
    assert np.isnan(unconditional.trial_values("box", "ei", "stalled")[1])  # no exposure columns


def test_a_study_cut_short_leaves_out_the_candidates_after_its_first_unfinished_eligible_trial():
    config = ExperimentConfig(scenes=("box",), trials=4, steps=3, methods=("ei", "random"))
    entries = (ScreenEntry(0, _row("box", 0, "random", 0, 0.4)), ScreenEntry(1, _row("box", 1, "random", 2, 0.3)),
               ScreenEntry(2, _row("box", 2, "random", 1, 0.2)), ScreenEntry(3, _row("box", 3, "random", 0, 0.5)))
    rows = [replace(_row("box", 1, m, 0, 0.3), step=s) for m in ("ei", "random") for s in range(3)]
    complete = {("box", 1, "ei"), ("box", 1, "random")}  # trial 2 (eligible) has not run yet
    study = unconditional_study(rows, complete, config, ScreenResult({"box": entries}))
    assert study.trials("box", "ei") == [0, 1]  # not trial 3, finished at step 0 but after trial 2
