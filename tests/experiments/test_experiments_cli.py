"""``bro-console experiment`` end to end on the tiny scene, and its refusals."""

import csv
import json
import subprocess
import sys
from pathlib import Path

from bro_console.cli import main
from bro_console.experiments.config import ExperimentConfig
from bro_console.experiments.trial import COLUMNS

TINY_SCENE = str(Path(__file__).parents[1] / "loop" / "tiny_box.toml")


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "bro_console.cli", "experiment", *args], capture_output=True,
                          text=True, timeout=300)


def test_cli_runs_a_tiny_study_and_reports_it(tmp_path):
    done = _cli("--scenes", TINY_SCENE, "--trials", "1", "--steps", "2", "--acq", "random,bald", "--mc-samples", "20",
                "--plane-samples", "50", "--untrained-members", "2", "--workers", "1", "--out", str(tmp_path),
                "--no-progress")
    assert done.returncode == 0, done.stderr
    assert "2 dissections run, 0 resumed, 0 failed" in done.stdout
    report = (tmp_path / "report.md").read_text()
    assert "--acq random,bald" in report and "bald - random" in report
    assert (tmp_path / "steps.csv").read_text().count("\n") == 1 + 2 * 2


def test_cli_quick_preset_takes_seed_plane_family_and_em_iterations(tmp_path, units_in_this_process, capsys):
    # in this process: the command's options reach the study (the console script and its process pool run
    # in test_cli_runs_a_tiny_study_and_reports_it)
    code = main(["experiment", "--preset", "quick", "--seed", "11", "--scenes", TINY_SCENE, "--trials", "1",
                 "--steps", "2", "--acq", "random", "--mc-samples", "20", "--plane-samples", "50",
                 "--em-iterations", "3", "--plane-family", "free", "--untrained-members", "2", "--workers", "1",
                 "--out", str(tmp_path), "--no-progress"])
    assert code == 0, capsys.readouterr().err
    with (tmp_path / "steps.csv").open(newline="") as file:
        reader = csv.DictReader(file)
        rows = list(reader)
    new = {"incision_accuracy_any_disc", "auprc_raw_soft", "auprc_visible_truth", "auprc_raw_truth",
           "auprc_raw_soft_truth", "q_star"}
    assert new <= set(reader.fieldnames) and tuple(reader.fieldnames) == COLUMNS
    assert {r["method"] for r in rows} == {"random", "noise"} and len(rows) == 2 * 2
    assert {int(r["seed"]) for r in rows} == {ExperimentConfig(seed=11).trial_seed(TINY_SCENE, 0)}
    stored = json.loads((tmp_path / "experiment.json").read_text())["config"]
    assert (stored["seed"], stored["em_iterations"], stored["plane_family"], stored["trials"]) == (11, 3, "free", 1)
    report = (tmp_path / "report.md").read_text()
    for needle in ("retraction planes free", "EM iterations 3", "master seed 11", "SBHM - hard", "SBHM - soft",
                   "any disc [95 % t]", "attached [95 % t]", "ray cast"):
        assert needle in report, needle


def test_cli_refuses_unknown_acquisitions_and_missing_weights(tmp_path, capsys):
    assert main(["experiment", "--acq", "ei,thompson", "--out", str(tmp_path / "a")]) == 2
    assert "thompson" in capsys.readouterr().err
    assert main(["experiment", "--scenes", TINY_SCENE, "--weights", str(tmp_path / "none.pt"), "--out",
                 str(tmp_path / "b")]) == 2
    assert "no ensemble weights" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
