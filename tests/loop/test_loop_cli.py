"""``bro-console run`` end to end: per-step JSON, a SIGKILLed run resumed from its session file gives
exactly the uninterrupted result, and every run ends with a summary that says why it ended."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bro_console.cli import main
from bro_console.store import SessionStore

TINY = str(Path(__file__).with_name("tiny_box.toml"))


def _run(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "bro_console.cli", "run", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def _lines(out: str) -> list[dict]:
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path, capsys):
    common = ("--scene", TINY, "--seed", "3", "--steps", "4", "--json")
    # the uninterrupted run and the resume in this process (the killed run is the console script's process)
    assert main(["run", *common, "--session", str(tmp_path / "full.db")]) in (0, 1)
    steps = _lines(capsys.readouterr().out)
    assert steps[-1]["summary"] is True
    assert {"step", "discs_left", "auprc", "incision_accuracy", "q_star", "seconds"} <= set(steps[0])

    killed = _run(*common, "--session", str(tmp_path / "cut.db"))
    seen = 0
    while seen < 2:  # let two steps commit, then kill the process without warning
        line = killed.stdout.readline()
        assert line, killed.stderr.read()
        seen += line.startswith('{"step"')
    os.kill(killed.pid, signal.SIGKILL)
    killed.wait(timeout=30)
    store = SessionStore(tmp_path / "cut.db")
    (session,) = store.sessions()
    committed = session.n_steps
    assert committed >= 2

    assert main(["run", "--session", str(tmp_path / "cut.db"), "--resume", str(session.id), "--json"]) in (0, 1)
    assert _lines(capsys.readouterr().out)[0]["step"] == committed
    reference = SessionStore(tmp_path / "full.db")
    (ref_session,) = reference.sessions()
    assert store.session(session.id).n_steps == reference.session(ref_session.id).n_steps
    for a, b in zip(reference.steps(ref_session.id), store.steps(session.id)):
        np.testing.assert_array_equal(a.mu_f, b.mu_f)
        assert a.proposal.acquisition_index == b.proposal.acquisition_index
        assert a.metrics == b.metrics


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["box", "cylinder", "ellipsoid"])
@pytest.mark.parametrize("seed", [1, 2])
def test_dissection_removes_every_disc_or_says_why(scene, seed):
    process = _run("--scene", scene, "--seed", str(seed), "--json")
    out, err = process.communicate(timeout=1800)
    summary = _lines(out)[-1]
    assert summary["summary"] is True
    assert summary["complete"] == (summary["discs_left"] == 0)
    assert summary["reason"] in ("all discs removed", "step limit"), err
    assert process.returncode == 0


def test_a_2_5_mm_grid_runs_on_the_spectral_solver_and_agrees_with_the_exact_one(tmp_path):
    """The tiny BOX on a 2.5 mm query grid (issue 25): ``auto`` takes the spectral solver, the session
    records its reduced map and marginal variances, and every step's p, q* and incision candidates match a
    run on the exact data-space solver."""
    fine = tmp_path / "tiny_fine.toml"
    fine.write_text(Path(TINY).read_text().replace("spacing_m = 0.01", "spacing_m = 0.0025"))
    runs = {}
    for solver in ("auto", "data"):
        assert main(["run", "--scene", str(fine), "--seed", "3", "--steps", "2", "--prior-variance", "1",
                     "--sbhm-solver", solver, "--session", str(tmp_path / f"{solver}.db")]) in (0, 1)
        store = SessionStore(tmp_path / f"{solver}.db")
        (session,) = store.sessions()
        runs[solver] = list(store.steps(session.id))
    spectral, exact = runs["auto"], runs["data"]
    assert len(spectral) == len(exact) >= 1
    for a, b in zip(spectral, exact):
        assert "spectral_tol" in a.sbhm_state and "spectral_tol" not in b.sbhm_state
        assert a.sigma_f.ndim == 1 and b.sigma_f.ndim == 2  # the compact map records marginal variances
        np.testing.assert_allclose(a.mu_f, b.mu_f, atol=1e-4)
        np.testing.assert_allclose(a.sigma_f, np.diag(b.sigma_f), atol=0.02)  # b: Monte-Carlo, 500 draws
        assert a.proposal.acquisition_index == b.proposal.acquisition_index
        assert a.metrics == pytest.approx(b.metrics, abs=1e-3)
