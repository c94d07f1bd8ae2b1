"""Run a study end to end: units (resuming), ``steps.csv``, figures and the markdown report.

Layout of ``out``::

    experiment.json       the study (refuses to resume a different one)
    screen_trials.json    with ``config.screen``: the eligible trials of each scene and where the screen is
    runs.json             every invocation on this folder: command, date, wall time, units run, commit
    trials/<key>.json     one file per finished unit, written as soon as it finishes
    steps.csv             all rows, merged at the end
    auprc_per_step.png, noise_study.png, incision_accuracy.png
    report.md
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable, Generator, Iterable
from contextlib import closing
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from bro_console.experiments import figures as figs
from bro_console.experiments.analysis import Study
from bro_console.experiments.backends import default_workers, run_process_pool, run_ray
from bro_console.experiments.config import ClassifierSource, ExperimentConfig
from bro_console.experiments.report import Provenance, build_report
from bro_console.experiments.screen import DEFAULT_MAX_CANDIDATES, ScreenResult, load_screen, run_screen
from bro_console.experiments.trial import TrialResult
from bro_console.experiments.results_io import (
    STEPS_CSV,
    load_trials,
    pin_study,
    save_trial,
    trial_path,
    write_atomic,
    write_steps_csv,
)
from bro_console.provenance import code_git_commit

BACKENDS = ("process", "ray")
RUNS_JSON = "runs.json"
SCREEN_TRIALS_JSON = "screen_trials.json"


@dataclass(frozen=True)
class ExperimentOutputs:
    """What :func:`run_experiment` wrote.

    Attributes:
        steps_csv, report: paths. figures: PNG paths.
        units_run: units run by this invocation; units_resumed: units found finished in ``out``.
        failures: unit key -> reason, for units that did not finish ("fault" or "error").
        wall_s: wall time of this invocation, seconds.
    """

    steps_csv: Path
    report: Path
    figures: tuple[Path, ...]
    units_run: int
    units_resumed: int
    failures: dict[str, str]
    wall_s: float


def machine_description() -> str:
    """CPU model, cores, OS (for the report)."""
    model = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def record_invocation(out: Path, provenance: Provenance, units_run: int) -> list[dict]:
    """Append this invocation to ``runs.json`` (every run that added units to ``out``, or re-reported it)."""
    path = out / RUNS_JSON
    history = json.loads(path.read_text()) if path.is_file() else []
    history.append({"command": provenance.command, "date_utc": provenance.date_utc, "wall_s": round(provenance.wall_s, 1),
                    "units_run": units_run, "git_commit": provenance.git_commit, "backend": provenance.backend,
                    "machine": provenance.machine})
    write_atomic(path, json.dumps(history, indent=1) + "\n")
    return history


def screened_trials(config: ExperimentConfig, out: Path) -> dict[str, list[int]] | None:
    """The trials of each scene a screened study runs (``screen_trials.json``); None without the screen.

    Raises:
        FileNotFoundError: a screened study whose screen has not been run yet.
    """
    if not config.screen:
        return None
    path = out / SCREEN_TRIALS_JSON
    if not path.is_file():
        raise FileNotFoundError(f"{out} is a screened study but holds no {SCREEN_TRIALS_JSON} (run it first)")
    return {scene: list(trials) for scene, trials in json.loads(path.read_text())["trials"].items()}


def study_screen(config: ExperimentConfig, out: Path) -> ScreenResult | None:
    """The screen a screened study in ``out`` used (None without the screen)."""
    if not config.screen:
        return None
    folder = Path(json.loads((out / SCREEN_TRIALS_JSON).read_text())["screen_folder"])
    return load_screen(folder, config.scenes, config)


def _screen(config: ExperimentConfig, out: Path, source: ClassifierSource, run: Callable[[list], Iterable[TrialResult]],
            screen_folder: Path | None, max_candidates: int) -> None:
    """Run (or resume) the step-0 screen and write ``screen_trials.json``."""
    folder = (screen_folder or out).resolve()
    screen = run_screen(config, folder, source, run, max_candidates)
    trials = {scene: screen.eligible(scene, config.trials) for scene in config.scenes}
    candidates = {scene: screen.candidates_used(scene, config.trials) for scene in config.scenes}
    write_atomic(out / SCREEN_TRIALS_JSON, json.dumps({"screen_folder": str(folder), "trials": trials,
                                                       "candidates": candidates}, indent=1) + "\n")


def folder_study(config: ExperimentConfig, out: Path, finished: dict[str, TrialResult] | None = None) -> Study:
    """The :class:`Study` of the units of ``config`` finished in ``out`` (``finished``: already loaded)."""
    units = config.units(screened_trials(config, out))
    finished = load_trials(out, units) if finished is None else finished
    rows = [row for unit in units if unit.key in finished for row in finished[unit.key].rows]
    complete = {(u.scene, u.trial, u.method) for u in units if u.key in finished and finished[u.key].status == "ok"}
    return Study(rows, config.steps, complete)


def _issue21_sections(config: ExperimentConfig, out: Path, study: Study, rows: list,
                      finished: dict[str, TrialResult]) -> list[str]:
    """The report's screen (screened studies only) and exposure sections."""
    from bro_console.experiments.screen_report import exposure_section, screen_section, unconditional_study

    lines = exposure_section(study, [m for m in config.methods if m in study.methods], config)
    screen = study_screen(config, out)
    if screen is not None:
        units = config.units(screened_trials(config, out))
        complete = {(u.scene, u.trial, u.method) for u in units if u.key in finished and finished[u.key].status == "ok"}
        lines = screen_section(study, unconditional_study(rows, complete, config, screen), config, screen) + lines
    return lines


def run_experiment(
    config: ExperimentConfig,
    out: str | Path,
    source: ClassifierSource = ClassifierSource(),
    backend: str = "process",
    workers: int | None = None,
    ray_address: str | None = None,
    progress: bool = True,
    command: str = "(python API)",
    time_budget_s: float | None = None,
    screen_folder: str | Path | None = None,
    max_candidates: int = DEFAULT_MAX_CANDIDATES,
) -> ExperimentOutputs:
    """Run every unit of ``config`` not yet finished in ``out``, then merge, plot and report.

    Args:
        config: the study.
        out: results folder (created; an existing one of the same study is resumed).
        source: the classifier the workers load.
        backend: "process" (local process pool) or "ray" (Ray tasks; ``ray_address`` None = local Ray or the
            one already initialised in this process).
        workers: process-pool size (default: one per core).
        progress: show a tqdm bar.
        command: the command line, for the report.
        time_budget_s: stop collecting results after this many seconds (units in flight finish, the rest
            are cancelled) and report on the finished units; a later call resumes. 0 = only re-merge and
            report what ``out`` holds.
        screen_folder: with ``config.screen``, where the step-0 screen is kept (default ``out``; a folder
            shared by studies with the same step-0 settings screens once for all of them).
        max_candidates: with ``config.screen``, at most this many candidate trials per scene.

    Raises:
        ValueError: bad backend or workers, or ``out`` holds a different study.
        FileNotFoundError: the ensemble weights do not exist.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if time_budget_s is not None and not time_budget_s >= 0:
        raise ValueError(f"time_budget_s must be None or >= 0, got {time_budget_s}")
    start = time.perf_counter()
    source.check()
    out = Path(out)
    pin_study(out, config, source)
    if backend == "ray":
        def run(units: list) -> Generator[TrialResult, None, None]:
            return run_ray(units, source, ray_address)
        backend_text = f"Ray tasks (address {ray_address or 'local'})"
    else:
        pool_size = default_workers() if workers is None else workers

        def run(units: list) -> Generator[TrialResult, None, None]:
            return run_process_pool(units, source, pool_size)
        backend_text = f"local process pool ({pool_size} workers)"
    if config.screen and time_budget_s != 0:
        _screen(config, out, source, run, None if screen_folder is None else Path(screen_folder), max_candidates)
    units = config.units(screened_trials(config, out))
    pending = [u for u in units if not trial_path(out, u).is_file()]
    resumed = len(units) - len(pending)
    if time_budget_s == 0:
        pending = []
    results = run(pending)
    by_key = {u.key: u for u in pending}
    from tqdm import tqdm

    ran = 0
    with closing(results), tqdm(total=len(units), initial=resumed, desc="dissections", unit="unit",
                                disable=not progress) as bar:
        for result in results:
            save_trial(out, by_key[result.key], result)
            ran += 1
            bar.update(1)
            if result.status != "ok":
                bar.write(f"{result.key}: {result.status}: {result.error.splitlines()[0] if result.error else ''}")
            if time_budget_s is not None and time.perf_counter() - start > time_budget_s:
                bar.write(f"time budget of {time_budget_s:.0f} s spent: reporting on the finished units")
                break
    return _write_outputs(config, out, source, backend_text, command, start, ran, resumed)


def _write_outputs(
    config: ExperimentConfig, out: Path, source: ClassifierSource, backend_text: str, command: str,
    start: float, units_run: int, resumed: int,
) -> ExperimentOutputs:
    units = config.units(screened_trials(config, out))
    finished = load_trials(out, units)
    rows = [row for unit in units if unit.key in finished for row in finished[unit.key].rows]
    steps_csv = out / STEPS_CSV
    write_steps_csv(steps_csv, rows)
    failures = {k: r.error for k, r in finished.items() if r.status != "ok"}
    study = folder_study(config, out, finished)
    paths = {
        "auprc": figs.auprc_figure(study, list(config.methods), out / "auprc_per_step.png"),
        "incision": figs.incision_figure(study, list(config.methods), out / "incision_accuracy.png"),
    }
    if config.noise_study:
        paths["noise"] = figs.noise_figure(study, out / "noise_study.png")
    wall_s = time.perf_counter() - start
    provenance = Provenance(
        command=command, machine=machine_description(), backend=backend_text, wall_s=wall_s,
        unit_seconds=sum(r.wall_s for r in finished.values()), resumed_units=resumed,
        units_finished=len(finished), units_total=len(units), git_commit=code_git_commit() or "unknown",
        date_utc=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
    )
    history = record_invocation(out, provenance, units_run)
    text = build_report(study, config, source, provenance, {k: p.name for k, p in paths.items()}, failures, history)
    text += "\n".join(_issue21_sections(config, out, study, rows, finished)) + "\n"
    report = out / "report.md"
    write_atomic(report, text)
    return ExperimentOutputs(steps_csv, report, tuple(paths.values()), units_run, resumed, failures, wall_s)

