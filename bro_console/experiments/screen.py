"""The step-0 screen (issue 21): which trial seeds leave a disc attached after step 0.

Step 0 is the same for every acquisition function: its q* is drawn at random from the trial seed
(Algorithm 1, "initialize") and planned on the prior map, so its retraction, map and incision depend
on the trial seed alone. Where step 0 cuts every disc, every method of that trial gives the same rows
and the paired difference is 0 by construction. The screened study therefore compares methods on the
trials whose step 0 leaves a disc attached, and draws candidate trials 0, 1, 2, ... of each scene until
``trials`` of them are eligible (or ``max_candidates`` were screened).

The screen conditions on the outcome of step 0 only, which no method can influence; it never conditions
on a trial still running later (that would select different trials per method).

Each candidate is run once, headless, for one step (method :data:`SCREEN_METHOD`, which does not matter
at step 0). The step-0 row of every candidate is kept (``screen/<key>.json``): the trials that step 0
finishes enter the paper's unconditional metric with that row carried forward, the same for every method.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

from bro_console.experiments.config import ClassifierSource, ExperimentConfig, TrialUnit
from bro_console.experiments.results_io import write_atomic
from bro_console.experiments.trial import StepRow, TrialResult

SCREEN_METHOD = "random"
"""The method the screen runs (any would do: step 0 does not depend on the acquisition function)."""

SCREEN_DIR = "screen"
SCREEN_JSON = "screen.json"
DEFAULT_MAX_CANDIDATES = 400
STEP0_SETTINGS = ("seed", "mc_samples", "em_iterations", "prior_variance", "em_tol", "em_accelerate", "plane_samples",
                  "plane_family")
"""The study settings step 0 depends on (with the classifier): a screen is shared by studies that agree on
them (the exposure policy and the acquisition function act from step 1 on)."""


@dataclass(frozen=True)
class ScreenEntry:
    """One screened candidate trial.

    Attributes:
        trial: the candidate's trial index (its seed is ``config.trial_seed(scene, trial)``).
        row: its step-0 row, or None when step 0 failed (``error``).
        error: "" or why step 0 did not finish (such a trial is not eligible).
    """

    trial: int
    row: StepRow | None
    error: str = ""

    @property
    def eligible(self) -> bool:
        """Step 0 finished and left at least one disc attached."""
        return self.row is not None and self.row.discs_left > 0


@dataclass(frozen=True)
class ScreenResult:
    """The screened candidates of every scene, in trial order (contiguous from 0)."""

    entries: dict[str, tuple[ScreenEntry, ...]]

    def eligible(self, scene: str, n: int) -> list[int]:
        """The first ``n`` eligible trials of ``scene`` (fewer when the screen ran out of candidates)."""
        return [e.trial for e in self.entries.get(scene, ()) if e.eligible][:n]

    def candidates_used(self, scene: str, n: int) -> int:
        """How many candidates were needed to find :meth:`eligible` (all screened ones if fewer were found)."""
        chosen = self.eligible(scene, n)
        if len(chosen) < n:
            return len(self.entries.get(scene, ()))
        return chosen[-1] + 1

    def first(self, scene: str, n: int) -> tuple[ScreenEntry, ...]:
        """The first ``n`` candidates (the unscreened, paper-style trial set)."""
        return self.entries.get(scene, ())[:n]


def screen_config(config: ExperimentConfig) -> ExperimentConfig:
    """The one-step study that screens ``config``'s trials (only step-0 settings matter)."""
    return replace(config, steps=1, methods=(SCREEN_METHOD,), noise_study=False, screen=False)


def screen_unit(config: ExperimentConfig, scene: str, trial: int) -> TrialUnit:
    """The one-step unit that screens trial ``trial`` of ``scene``."""
    one_step = screen_config(config)
    return TrialUnit(scene, trial, SCREEN_METHOD, one_step.trial_seed(scene, trial), one_step)


def _pin(folder: Path, config: ExperimentConfig, source: ClassifierSource) -> None:
    """Write ``screen.json`` or check that the screen there was made with the same step-0 settings."""
    settings, defaults = config.to_json(), ExperimentConfig().to_json()
    pinned = {"config": {k: settings[k] for k in STEP0_SETTINGS}, "classifier": source.record()}
    path = folder / SCREEN_JSON
    if path.is_file():
        stored = json.loads(path.read_text())
        # a screen pinned before a setting existed was made with that setting's default (the paper's)
        stored["config"] = {k: stored["config"].get(k, defaults[k]) for k in STEP0_SETTINGS}
        if stored != json.loads(json.dumps(pinned)):
            raise ValueError(f"screen: {folder} holds a screen made with other step-0 settings ({path})")
        return
    write_atomic(path, json.dumps(pinned, indent=2, sort_keys=True) + "\n")


def _entry_path(folder: Path, unit: TrialUnit) -> Path:
    return folder / SCREEN_DIR / f"{unit.key}.json"


def load_screen(folder: Path, scenes: Iterable[str], config: ExperimentConfig) -> ScreenResult:
    """The candidates screened in ``folder``, contiguous from trial 0 for each scene."""
    entries: dict[str, tuple[ScreenEntry, ...]] = {}
    for scene in scenes:
        found: list[ScreenEntry] = []
        while (path := _entry_path(folder, screen_unit(config, scene, len(found)))).is_file():
            result = TrialResult.from_json(json.loads(path.read_text()))
            ok = result.status == "ok" and len(result.rows) == 1
            found.append(ScreenEntry(len(found), result.rows[0] if ok else None, "" if ok else result.error or result.status))
        entries[scene] = tuple(found)
    return ScreenResult(entries)


def next_batch(screened: int, eligible: int, needed: int, max_candidates: int) -> int:
    """How many more candidates to screen: enough for ``needed`` more eligible trials at the eligible
    rate seen so far (+25 %, at least ``needed``; rate 1 / (screened + 1) while none was eligible),
    capped so that at most ``max_candidates`` are screened in all."""
    if needed <= 0 or screened >= max_candidates:
        return 0
    rate = eligible / screened if eligible else 1.0 / (screened + 1)
    return min(max_candidates - screened, max(needed, math.ceil(1.25 * needed / rate)))


Runner = Callable[[list[TrialUnit]], Iterable[TrialResult]]


def run_screen(config: ExperimentConfig, folder: Path, source: ClassifierSource, run: Runner,
               max_candidates: int = DEFAULT_MAX_CANDIDATES) -> ScreenResult:
    """Screen candidates of every scene of ``config`` until ``config.trials`` are eligible (resumable).

    Args:
        config: the study (its step-0 settings, trials, seed, scenes).
        folder: where ``screen.json`` and ``screen/<key>.json`` live (a study folder or a shared one).
        source: the classifier.
        run: runs units and yields their results (the study's process pool or Ray backend).
        max_candidates: at most this many candidates per scene.

    Raises:
        ValueError: ``folder`` holds a screen made with other step-0 settings.
    """
    folder = Path(folder)
    _pin(folder, config, source)
    while True:
        screen = load_screen(folder, config.scenes, config)
        pending: list[TrialUnit] = []
        for scene in config.scenes:
            done = screen.entries[scene]
            found = sum(e.eligible for e in done)
            count = next_batch(len(done), found, config.trials - found, max_candidates)
            pending += [screen_unit(config, scene, trial) for trial in range(len(done), len(done) + count)]
        if not pending:
            return screen
        by_key = {unit.key: unit for unit in pending}
        for result in run(pending):
            path = _entry_path(folder, by_key[result.key])
            write_atomic(path, json.dumps(result.to_json(), allow_nan=False) + "\n")
