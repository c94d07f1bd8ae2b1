"""Statistics of a study: per-step means with 95 % intervals, per-trial summaries, paired differences.

Per-trial summaries (one number per (scene, trial, method)):

* ``mean_auprc``: the mean of AUPRC over the ``steps`` steps (the normalised area under the
  AUPRC-over-time curve of the paper's acquisition figure; finished trials padded with 1.0);
* ``first_auprc`` / ``final_auprc``: AUPRC at the first / last step (every method of a trial maps the
  same data at step 0, so ``first_auprc`` compares the maps alone);
* ``steps_used``: steps the dissection ran (the step limit unless every disc was cut before it);
* ``cleared``: 1 if every disc was cut within the step limit, else 0;
* ``incision_accuracy`` / ``incision_accuracy_any_disc``: candidates inside an expanded disc (attached
  at that step / any original disc) over all candidates, pooled over the trial's steps,
  sum_t a_t k_t / sum_t k_t with k_t candidates and accuracy a_t at step t (NaN when the trial proposed
  no candidate);
* ``unfinished``: 1 - ``cleared``; ``steps_to_clear``: ``steps_used`` of a cleared trial (NaN if not);
* ``stalled`` (issue 21): 1 if the trial has a stall, 3 or more consecutive steps whose retractions targeted
  the same q* and none of which exposed it by the ray cast (:func:`stall_count`; NaN for rows stored
  without exposure columns); ``repeated``: 1 if some
  q* was the target of 3 or more consecutive retractions, exposed or not (the issue-21 audit's count,
  which rows without exposure columns also allow);
* ``exposure_rate``: the fraction of the retractions of steps 1, 2, ... (chosen by the method; step 0's is
  the shared random one) that exposed their q* by the ray cast; ``judged_exposure_rate``: the same by the
  loop's own judgement; ``judgement_agreement``: the fraction where the two agree (NaN without such steps);
* the noise study's :data:`NOISE_SCORES` (e.g. ``sbhm_visible``, ``raw_visible``): the mean over steps of
  one AUPRC column (``steps.csv``, see :mod:`bro_console.experiments.trial`), over the steps where it is
  defined and the dissection was still running (carried-forward steps would add the same 1.0 to both);

Only complete trials (status "ok", ``steps`` rows) enter the summaries. Paired differences (method minus
baseline, same scene and trial seed) are reported with a 95 % Student-t interval and a 95 % paired
bootstrap percentile interval (resampling trials, 10,000 resamples, seeded).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from bro_console.experiments.trial import StepRow

BOOTSTRAP_RESAMPLES = 10_000

NOISE_SCORES = {
    "sbhm_visible": "auprc_visible",
    "raw_visible": "auprc_raw",
    "raw_soft_visible": "auprc_raw_soft",
    "sbhm_truth": "auprc_visible_truth",
    "raw_truth": "auprc_raw_truth",
    "raw_soft_truth": "auprc_raw_soft_truth",
}
"""Per-trial noise-study summaries: summary name -> the ``steps.csv`` AUPRC column it averages."""

ACCURACY_COLUMNS = ("incision_accuracy", "incision_accuracy_any_disc")


@dataclass(frozen=True)
class Interval:
    """A mean with a 95 % interval over n values (lo = hi = mean for n = 1; NaN for n = 0)."""

    mean: float
    lo: float
    hi: float
    n: int


@dataclass(frozen=True)
class PairedDifference:
    """method - baseline over trials where both are complete.

    Attributes:
        t: mean with the Student-t 95 % interval. bootstrap_lo / bootstrap_hi: paired bootstrap 95 %.
        wins: trials where the method is strictly better; losses: strictly worse.
    """

    scene: str
    method: str
    baseline: str
    metric: str
    t: Interval
    bootstrap_lo: float
    bootstrap_hi: float
    wins: int
    losses: int


def t_interval(values: Sequence[float] | np.ndarray) -> Interval:
    """Mean and 95 % Student-t interval of the finite values."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return Interval(math.nan, math.nan, math.nan, 0)
    mean = float(v.mean())
    if v.size == 1:
        return Interval(mean, mean, mean, 1)
    half = float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return Interval(mean, mean - half, mean + half, int(v.size))


def bootstrap_interval(differences: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """95 % percentile interval of the mean of ``differences`` (n,) over trial resamples."""
    d = np.asarray(differences, dtype=np.float64)
    if d.size == 0:
        return math.nan, math.nan
    picks = np.random.default_rng(seed).integers(0, d.size, size=(BOOTSTRAP_RESAMPLES, d.size))
    means = d[picks].mean(axis=1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired_difference(
    a: dict[int, float], b: dict[int, float], label: tuple[str, str, str, str], seed: int = 0
) -> PairedDifference:
    """a - b over the trials where both are finite; ``label`` = (scene, method, baseline, metric)."""
    d = np.array([a[t] - b[t] for t in a if t in b and np.isfinite(a[t]) and np.isfinite(b[t])])
    lo, hi = bootstrap_interval(d, seed)
    return PairedDifference(*label, t_interval(d), lo, hi, int(np.sum(d > 0)), int(np.sum(d < 0)))


class Study:
    """The rows of one study, indexed by (scene, method, trial), with its summaries.

    Args:
        rows: every row of ``steps.csv``.
        steps: the study's step count (a trial is complete when it has this many rows).
        complete: keys ``(scene, trial, method)`` of the units that finished with status "ok".
    """

    def __init__(self, rows: Sequence[StepRow], steps: int, complete: set[tuple[str, int, str]]) -> None:
        self.steps = steps
        self.scenes = list(dict.fromkeys(r.scene for r in rows))
        self.methods = list(dict.fromkeys(r.method for r in rows))
        self._trials: dict[tuple[str, str, int], list[StepRow]] = {}
        for row in rows:
            self._trials.setdefault((row.scene, row.method, row.trial), []).append(row)
        for key in list(self._trials):
            trial_rows = sorted(self._trials[key], key=lambda r: r.step)
            if (key[0], key[2], key[1]) not in complete or len(trial_rows) != steps:
                del self._trials[key]
            else:
                self._trials[key] = trial_rows

    def trials(self, scene: str, method: str) -> list[int]:
        """Complete trials of (scene, method), sorted."""
        return sorted(t for (s, m, t) in self._trials if s == scene and m == method)

    def step_matrix(self, scene: str, method: str, column: str) -> np.ndarray:
        """(n_trials, steps) values of ``column`` over the complete trials."""
        return np.array(
            [[getattr(r, column) for r in self._trials[(scene, method, t)]] for t in self.trials(scene, method)],
            dtype=np.float64,
        ).reshape(-1, self.steps)

    def per_step(self, scene: str, method: str, column: str, running_only: bool = False) -> list[Interval]:
        """Mean and 95 % t-interval of ``column`` at each step, over trials (``running_only``: leave out
        the carried-forward steps of finished dissections, so n falls as trials finish)."""
        matrix = self.step_matrix(scene, method, column)
        if running_only:
            matrix = np.where(self.step_matrix(scene, method, "carried") > 0, np.nan, matrix)
        return [t_interval(matrix[:, step]) for step in range(self.steps)]

    def trial_values(self, scene: str, method: str, metric: str) -> dict[int, float]:
        """One summary value per complete trial (metrics in the module docstring)."""
        return {t: _summary(self._trials[(scene, method, t)], metric) for t in self.trials(scene, method)}

    def summary(self, scene: str, method: str, metric: str) -> Interval:
        return t_interval(list(self.trial_values(scene, method, metric).values()))

    def mean_over_methods(self, scene: str, methods: Sequence[str], metric: str) -> dict[int, float]:
        """Per trial, the mean of ``metric`` over ``methods`` (those where it is finite), for the trials
        complete for every method: one value per tissue, so the values stay independent across trials."""
        values = [self.trial_values(scene, m, metric) for m in methods]
        trials = set.intersection(*(set(v) for v in values)) if values else set()
        means = {t: [v[t] for v in values if np.isfinite(v[t])] for t in sorted(trials)}
        return {t: float(np.mean(m)) for t, m in means.items() if m}

    def paired(self, scene: str, method: str, baseline: str, metric: str, seed: int = 0) -> PairedDifference:
        """``metric`` of ``method`` minus ``baseline``, paired by trial."""
        a = self.trial_values(scene, method, metric)
        b = self.trial_values(scene, baseline, metric)
        return paired_difference(a, b, (scene, method, baseline, metric), seed)

    def member_precision_recall(self, methods: Sequence[str]) -> tuple[float, float]:
        """Pooled precision and recall of the members' "attached" argmax over visible points."""
        tp = fp = fn = 0
        for (_, method, _), trial_rows in self._trials.items():
            if method in methods:
                tp += sum(r.member_tp for r in trial_rows)
                fp += sum(r.member_fp for r in trial_rows)
                fn += sum(r.member_fn for r in trial_rows)
        precision = tp / (tp + fp) if tp + fp else math.nan
        recall = tp / (tp + fn) if tp + fn else math.nan
        return precision, recall


STALL_LENGTH = 3


def stall_count(targets: Sequence[int], exposed: Sequence[int], length: int = STALL_LENGTH) -> int:
    """Runs of at least ``length`` consecutive steps whose retraction targeted the same q* (>= 0) and did
    not expose it (``exposed`` 0; 1 exposed, -1 unknown both end a run). Pass ``exposed`` all 0 to count
    repeated targets regardless of exposure."""
    runs = current = 0
    previous = None
    for target, seen in zip(targets, exposed):
        if target < 0 or seen != 0:
            current, previous = 0, None
            continue
        current = current + 1 if target == previous else 1
        previous = target
        runs += int(current == length)
    return runs


def _exposure(rows: list[StepRow], metric: str) -> float:
    steps = [r for r in rows if not r.carried and r.step > 0 and r.q_star_exposed_truth >= 0 and r.q_star_exposed >= 0]
    if not steps:
        return math.nan
    if metric == "exposure_rate":
        return float(np.mean([r.q_star_exposed_truth for r in steps]))
    if metric == "judged_exposure_rate":
        return float(np.mean([r.q_star_exposed for r in steps]))
    return float(np.mean([r.q_star_exposed == r.q_star_exposed_truth for r in steps]))


EXPOSURE_METRICS = ("exposure_rate", "judged_exposure_rate", "judgement_agreement")


def _summary(rows: list[StepRow], metric: str) -> float:
    if metric == "mean_auprc":
        return float(np.mean([r.auprc for r in rows]))
    if metric == "first_auprc":
        return rows[0].auprc
    if metric == "final_auprc":
        return rows[-1].auprc
    if metric == "steps_used":
        return float(sum(1 for r in rows if not r.carried))
    if metric == "cleared":
        return float(rows[-1].discs_left == 0)
    if metric == "unfinished":
        return float(rows[-1].discs_left > 0)
    if metric == "steps_to_clear":
        return float(sum(1 for r in rows if not r.carried)) if rows[-1].discs_left == 0 else math.nan
    running = [r for r in rows if not r.carried]
    if metric == "stalled":
        if any(r.q_star_exposed_truth < 0 for r in running if r.step > 0):
            return math.nan  # rows without exposure columns (before issue 21): use "repeated"
        return float(stall_count([r.retraction_q_star for r in running], [r.q_star_exposed_truth for r in running]) > 0)
    if metric == "repeated":
        targets = [running[0].retraction_q_star] + [r.q_star for r in running[:-1]] if running else []
        return float(stall_count(targets, [0] * len(targets)) > 0)
    if metric in EXPOSURE_METRICS:
        return _exposure(rows, metric)
    if metric in NOISE_SCORES:
        values = [getattr(r, NOISE_SCORES[metric]) for r in rows if not r.carried]
        values = [v for v in values if np.isfinite(v)]
        return float(np.mean(values)) if values else math.nan
    if metric in ACCURACY_COLUMNS:
        cut = [(getattr(r, metric), r.incision_candidates) for r in rows if r.incision_candidates > 0]
        if not cut or any(not np.isfinite(a) for a, _ in cut):
            return math.nan
        return float(sum(a * n for a, n in cut) / sum(n for _, n in cut))
    raise ValueError(f"metric must be mean_auprc, first_auprc, final_auprc, steps_used, cleared, unfinished, "
                     f"steps_to_clear, stalled, repeated, one of {EXPOSURE_METRICS}, one of {ACCURACY_COLUMNS} or "
                     f"one of {tuple(NOISE_SCORES)}, got {metric!r}")
