"""The study runner on a tiny study: CSV columns, figures, report, pairing, resume, refusals."""

import csv
import io
import json
import math
from dataclasses import replace

import pytest

from bro_console.experiments.analysis import bootstrap_interval, t_interval
from bro_console.experiments.config import ExperimentConfig, preset
from bro_console.experiments.results_io import read_steps_csv
from bro_console.experiments.runner import run_experiment
from bro_console.experiments.trial import carried_row

REQUIRED = {"scene", "trial", "method", "step", "auprc", "discs_left", "incision_candidates", "incision_accuracy",
            "seconds"}


def test_tiny_study_writes_csv_figures_report_and_resumes(tmp_path, tiny_config, untrained, run_units_here):
    outputs = run_experiment(tiny_config, tmp_path, untrained, workers=2, progress=False, command="pytest")
    assert outputs.units_run == 8 and outputs.units_resumed == 0 and outputs.failures == {}
    with outputs.steps_csv.open(newline="") as file:
        reader = csv.DictReader(file)
        assert REQUIRED <= set(reader.fieldnames)
        rows = list(reader)
    assert len(rows) == 2 * 4 * 3  # trials x (3 methods + noise study) x steps
    assert {r["method"] for r in rows} == {"ei", "random", "bald", "noise"}
    for row in rows:
        assert 0.0 <= float(row["auprc"]) <= 1.0 and int(row["discs_left"]) >= 0 and float(row["seconds"]) >= 0
    # Paired: every method of a trial runs on the same scene seed, and step 0 (same random q*, same
    # tissue, same ensemble) is identical for every ensemble method.
    for trial in ("0", "1"):
        first = {r["method"]: r for r in rows if r["trial"] == trial and r["step"] == "0"}
        assert len({r["seed"] for r in first.values()}) == 1
        assert first["ei"]["auprc"] == first["random"]["auprc"] == first["bald"]["auprc"]
    for png in outputs.figures:
        assert png.stat().st_size > 5000 and png.read_bytes()[:4] == b"\x89PNG"
    assert {p.name for p in outputs.figures} == {"auprc_per_step.png", "noise_study.png", "incision_accuracy.png"}
    report = outputs.report.read_text()
    for needle in ("0.549", "0.681", "0.760", "0.343", "0.584", "ei - random", "bald - random", "bald - ei",
                   "Noise study", "UNTRAINED", "Command: `pytest`", "SBHM - hard", "SBHM - soft", "any disc",
                   "retraction planes centre"):
        assert needle in report, needle
    assert "![AUPRC per step](auprc_per_step.png)" in report

    before = outputs.steps_csv.read_text()
    for key in ("tiny_box-001-ei", "tiny_box-000-random", "tiny_box-001-bald", "tiny_box-000-noise"):
        (tmp_path / "trials" / f"{key}.json").unlink()
    # rerun in this process, every method: the same numbers as the pool's workers (the Ray test compares
    # Ray with this process)
    run_units_here()
    again = run_experiment(tiny_config, tmp_path, untrained, workers=1, progress=False)
    assert again.units_run == 4 and again.units_resumed == 4
    def timeless(text: str) -> list[dict[str, str]]:  # every column but the step's wall time
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(io.StringIO(text))]
    assert timeless(again.steps_csv.read_text()) == timeless(before)

    with pytest.raises(ValueError, match="different study"):
        run_experiment(replace(tiny_config, steps=4), tmp_path, untrained, progress=False)


def test_trial_files_are_json_and_round_trip_through_the_csv(tmp_path, tiny_config, untrained, units_in_this_process):
    config = replace(tiny_config, trials=1, methods=("random",), noise_study=False)
    outputs = run_experiment(config, tmp_path, untrained, workers=1, progress=False)
    stored = json.loads((tmp_path / "trials" / "tiny_box-000-random.json").read_text())
    assert stored["status"] == "ok" and len(stored["rows"]) == 3
    rows = read_steps_csv(outputs.steps_csv)
    assert [r.step for r in rows] == [0, 1, 2]
    assert rows[0].auprc == pytest.approx(stored["rows"][0]["auprc"], abs=0)
    assert all(math.isnan(r.incision_accuracy) == (r.incision_candidates == 0) for r in rows)


def test_finished_dissections_are_carried_forward_at_auprc_one(tiny_config):
    unit = tiny_config.units()[0]
    row = carried_row(unit, 5)
    assert (row.step, row.auprc, row.auprc_visible, row.auprc_raw, row.discs_left, row.carried) == (5, 1, 1, 1, 0, 1)


def test_intervals_match_textbook_values():
    interval = t_interval([1.0, 2.0, 3.0, 4.0])
    # mean 2.5, s = 1.2910, t_{0.975, 3} = 3.1824: half-width 2.0543
    assert (interval.mean, interval.n) == (2.5, 4)
    assert interval.hi - interval.mean == pytest.approx(2.0543, abs=1e-4)
    assert t_interval([math.nan]).n == 0 and t_interval([0.7]).lo == 0.7
    lo, hi = bootstrap_interval([0.1, 0.2, 0.3, 0.4, 0.5], seed=1)
    assert 0.1 < lo < 0.3 < hi < 0.5


def test_presets_and_bad_input(untrained):
    quick = preset("quick")
    assert quick.scenes == ("box", "cylinder", "ellipsoid") and "bald" in quick.methods and quick.noise_study
    assert preset("paper").trials == 30 and preset("paper").steps == 20
    assert preset("quick", trials=5).trials == 5
    assert preset("quick").units()[0].loop_settings().plane_family == "centre"
    assert preset("quick", plane_family="free").units()[0].loop_settings().plane_family == "free"
    with pytest.raises(ValueError, match="plane_family"):
        ExperimentConfig(plane_family="diagonal")
    with pytest.raises(ValueError, match="preset"):
        preset("huge")
    with pytest.raises(ValueError, match="methods"):
        ExperimentConfig(methods=("ei", "thompson"))
    with pytest.raises(ValueError, match="backend"):
        run_experiment(ExperimentConfig(), "/nonexistent", untrained, backend="slurm")
    config = ExperimentConfig(trials=3)
    seeds = {config.trial_seed(scene, trial) for scene in config.scenes for trial in range(3)}
    assert len(seeds) == 9  # distinct tissue per (scene, trial)


def test_time_budget_reports_a_partial_study_and_a_later_call_completes_it(tmp_path, tiny_config, untrained,
                                                                           run_units_here):
    config = replace(tiny_config, methods=("random",), noise_study=False)
    partial = run_experiment(config, tmp_path, untrained, workers=1, progress=False, time_budget_s=1e-3)
    assert partial.units_run == 1  # the first result spends the budget; the queued unit is cancelled
    assert "1 of 2 dissections finished (PARTIAL" in partial.report.read_text()
    run_units_here()  # the rest is the runner's bookkeeping
    only_report = run_experiment(config, tmp_path, untrained, progress=False, time_budget_s=0)
    assert only_report.units_run == 0 and only_report.units_resumed == 1
    rest = run_experiment(config, tmp_path, untrained, workers=1, progress=False)
    assert rest.units_run == 1 and "2 of 2 dissections finished" in rest.report.read_text()


def test_every_invocation_is_recorded_in_runs_json(tmp_path, tiny_config, untrained, units_in_this_process):
    config = replace(tiny_config, trials=1, methods=("random",), noise_study=False)
    run_experiment(config, tmp_path, untrained, workers=1, progress=False, command="first")
    outputs = run_experiment(config, tmp_path, untrained, progress=False, command="second", time_budget_s=0)
    history = json.loads((tmp_path / "runs.json").read_text())
    assert [(h["command"], h["units_run"]) for h in history] == [("first", 1), ("second", 0)]
    assert "`first` at" in outputs.report.read_text()
