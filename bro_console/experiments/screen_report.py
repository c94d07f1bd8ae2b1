"""The report's issue-21 sections: the step-0 screen, the paper's unconditional comparison beside it, and
exposure feedback (stalls, exposure rate, unfinished dissections, steps to clear)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from bro_console.experiments.analysis import Study
from bro_console.experiments.config import ExperimentConfig, TrialUnit
from bro_console.experiments.report import BASELINE, _paired_table, format_interval, format_number
from bro_console.experiments.screen import ScreenResult
from bro_console.experiments.trial import StepRow, carried_row


def unconditional_study(rows: Sequence[StepRow], complete: set[tuple[str, int, str]], config: ExperimentConfig,
                        screen: ScreenResult) -> Study:
    """The paper's design: trials 0 .. ``config.trials`` - 1 of every scene, unscreened. An eligible one
    is the screened study's own dissection; one that step 0 finished is its screen row carried forward
    at AUPRC 1.0, the same for every method (their paired difference is 0).

    A study cut short (a time budget) has run only its first eligible trials; then only the candidates
    before the first eligible trial not complete for every method enter, so that finished-at-step-0 trials
    are not over-represented."""
    methods = config.methods
    done = set(complete)
    horizon = {}
    for scene in config.scenes:
        pending = [e.trial for e in screen.first(scene, config.trials)
                   if e.eligible and not all((scene, e.trial, m) in done for m in methods)]
        horizon[scene] = min(pending, default=config.trials)
    kept = [r for r in rows if r.trial < horizon.get(r.scene, 0)]
    for scene in config.scenes:
        for entry in screen.first(scene, horizon[scene]):
            if entry.eligible or entry.row is None:
                continue
            for method in methods:
                unit = TrialUnit(scene, entry.trial, method, entry.row.seed, config)
                kept.append(replace(entry.row, method=method))
                kept += [carried_row(unit, step) for step in range(1, config.steps)]
                done.add((scene, entry.trial, method))
    return Study(kept, config.steps, done)


def screen_section(study: Study, unconditional: Study, config: ExperimentConfig, screen: ScreenResult) -> list[str]:
    """The screen's counts and both comparisons against random (screened, then unconditional)."""
    lines = ["", "## Step-0 screen (issue 21)", "",
             "Step 0 is the same for every method (random q*, prior map), so where it cuts every disc the",
             "methods cannot differ. The primary comparison takes the first trials whose step 0 leaves a disc",
             f"attached, candidates 0, 1, 2, ... until {config.trials} are eligible (it conditions on step 0 only,",
             "never on a later step). Beside it, the paper's unconditional design: trials 0 .. "
             f"{config.trials - 1}, those finished at step 0 carried forward at AUPRC 1.0 for every method.", "",
             "| scene | candidates screened | eligible among them | trials used | eligible among the first "
             f"{config.trials} |", "|---|---|---|---|---|"]
    for scene in config.scenes:
        entries = screen.entries.get(scene, ())
        used = screen.candidates_used(scene, config.trials)
        first = screen.first(scene, config.trials)
        lines.append(f"| {Path(scene).stem} | {len(entries)} | {sum(e.eligible for e in entries)} | "
                     f"{len(screen.eligible(scene, config.trials))} (of the first {used} candidates) | "
                     f"{sum(e.eligible for e in first)} of {len(first)} |")
    methods = [m for m in config.methods if m in study.methods]
    pairs = [(m, BASELINE) for m in methods if m != BASELINE] if BASELINE in methods else []
    if pairs:
        lines += ["", "### Screened: method - random, mean AUPRC over steps (primary)", "",
                  *_paired_table(study, pairs, "mean_auprc"),
                  "", "### Unconditional (the paper's design): method - random, mean AUPRC over steps", "",
                  *_paired_table(unconditional, pairs, "mean_auprc")]
    return lines


def exposure_section(study: Study, methods: Sequence[str], config: ExperimentConfig) -> list[str]:
    """Per scene and method: stalls, repeated targets, unfinished dissections, steps to clear, exposure."""
    lines = ["", "## Exposure feedback and stalls (issue 21)", "",
             f"Exposure policy: `{config.exposure_policy}` (`bro_console.core.exposure`). A **stall** is 3 or more",
             "consecutive steps whose retractions targeted the same q* without exposing it (ray cast);",
             "**repeated** counts 3+ consecutive retractions at one q*, exposed or not (the audit's count).",
             "**exposed** is the fraction of the retractions of steps >= 1 that exposed their q* by the ray",
             "cast; **judged** the loop's own judgement (the ensemble's occlusion mask), **agreement** how often",
             "the two agree. **steps to clear** averages over the trials that cut every disc.", "",
             "| scene | method | n | stalled trials | repeated trials | unfinished | steps to clear | exposed | "
             "judged | agreement |", "|---|---|---|---|---|---|---|---|---|---|"]
    for scene in study.scenes:
        for method in methods:
            n = len(study.trials(scene, method))
            if not n:
                continue
            def count(metric: str) -> str:
                values = [v for v in study.trial_values(scene, method, metric).values() if np.isfinite(v)]
                return str(int(round(sum(values)))) if values else "n/a"
            lines.append(
                f"| {Path(scene).stem} | {method} | {n} | {count('stalled')} | {count('repeated')} | "
                f"{count('unfinished')} | {format_interval(study.summary(scene, method, 'steps_to_clear'))} | "
                f"{format_number(study.summary(scene, method, 'exposure_rate').mean, 2)} | "
                f"{format_number(study.summary(scene, method, 'judged_exposure_rate').mean, 2)} | "
                f"{format_number(study.summary(scene, method, 'judgement_agreement').mean, 2)} |")
    return lines
