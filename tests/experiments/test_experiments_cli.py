"""``bro-console experiment`` end to end on the tiny scene, and its refusals."""

import subprocess
import sys
from pathlib import Path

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


def test_cli_refuses_unknown_acquisitions_and_missing_weights(tmp_path):
    bad = _cli("--acq", "ei,thompson", "--out", str(tmp_path / "a"))
    assert bad.returncode == 2 and "thompson" in bad.stderr
    missing = _cli("--scenes", TINY_SCENE, "--weights", str(tmp_path / "none.pt"), "--out", str(tmp_path / "b"))
    assert missing.returncode == 2 and "no ensemble weights" in missing.stderr
    assert not (tmp_path / "b").exists()
