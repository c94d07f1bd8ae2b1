"""Paired comparison of two studies of the same trials that differ in a setting (e.g. the SBHM's EM
iterations, 20 vs 200; issue 16).

Two studies with the same master seed and scenes give every (scene, trial) the same trial seed, so the
same (scene, trial, method) unit in both runs on the same tissue from the same first, random q*. For each
summary metric m of :mod:`bro_console.experiments.analysis` the comparison is the paired difference
m_A - m_B over the trials complete in both (95 % Student-t and paired bootstrap intervals).

q* agreement: ``q_star`` at step t is the point the acquisition chose from the map updated at t; a
trial takes part when both runs proposed a q* at step 0 (a dissection that cut every disc at step 0
proposes none).

* first proposal: the fraction of those trials whose step-0 q* is the same in A and B. At step 0 both
  maps were updated on the same data (same tissue, same random first retraction), so this isolates the
  setting's effect on the argmax of the acquisition function (``first_auprc`` does the same for the map);
* every step: the fraction of (trial, step) pairs, over the steps both dissections were still running and
  proposed a q*, where the two q* are the same. Once the two runs pick different points their data differ,
  so later steps compare diverged dissections;
* identical runs: trials whose q* sequences agree at every step (same length included).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bro_console.experiments.analysis import Study, paired_difference
from bro_console.experiments.config import NOISE_METHOD, ExperimentConfig
from bro_console.experiments.report import format_interval, format_number, verdict
from bro_console.experiments.results_io import read_study_config
from bro_console.experiments.runner import folder_study

COMPARED_METRICS = ("first_auprc", "mean_auprc", "final_auprc", "incision_accuracy", "incision_accuracy_any_disc", "steps_used",
                    "unfinished", "stalled", "exposure_rate")
NOISE_METRICS = ("sbhm_visible", "sbhm_truth", "raw_visible")
_DIRECTION = {"better": "A higher", "worse": "A lower"}  # a higher steps_used is not "better"


@dataclass(frozen=True)
class QStarAgreement:
    """How often two studies chose the same q* for one (scene, method); definitions in the module docstring.

    Attributes:
        trials: trials complete in both where both proposed a q* at step 0 (the denominator of the others).
    """

    scene: str
    method: str
    trials: int
    first_same: int
    steps_same: int
    steps_compared: int
    identical_runs: int


def q_star_agreement(a: Study, b: Study, scene: str, method: str) -> QStarAgreement:
    """q* agreement of ``method`` on ``scene`` over the trials complete in both studies."""
    if a.steps != b.steps:
        raise ValueError(f"the studies have different step counts ({a.steps} and {b.steps})")
    trials = sorted(set(a.trials(scene, method)) & set(b.trials(scene, method)))
    rows = lambda study: {t: i for i, t in enumerate(study.trials(scene, method))}
    index_a, index_b = rows(a), rows(b)
    q_a, q_b = (s.step_matrix(scene, method, "q_star") for s in (a, b))
    run_a, run_b = (s.step_matrix(scene, method, "carried") == 0 for s in (a, b))
    proposed = first_same = steps_same = steps_compared = identical = 0
    for trial in trials:
        qa, qb = q_a[index_a[trial]], q_b[index_b[trial]]
        both = run_a[index_a[trial]] & run_b[index_b[trial]] & (qa >= 0) & (qb >= 0)
        if not both[0]:
            continue
        proposed += 1
        first_same += int(qa[0] == qb[0])
        steps_same += int(np.sum(qa[both] == qb[both]))
        steps_compared += int(both.sum())
        identical += int(np.array_equal(np.where(run_a[index_a[trial]], qa, -2), np.where(run_b[index_b[trial]], qb, -2)))
    return QStarAgreement(scene, method, proposed, first_same, steps_same, steps_compared, identical)


def _differences(config_a: ExperimentConfig, config_b: ExperimentConfig) -> str:
    a, b = asdict(config_a), asdict(config_b)
    changed = [f"{k} {a[k]} vs {b[k]}" for k in a if a[k] != b[k]]
    return ", ".join(changed) or "none"


def comparison_report(out_a: str | Path, out_b: str | Path) -> str:
    """Markdown: the paired differences A - B of :data:`COMPARED_METRICS` (and of the noise study's
    SBHM and raw AUPRC when both ran it) and the q* agreement, per scene and method.

    Raises:
        FileNotFoundError: a folder holds no study.
        ValueError: the studies are not of the same trials (master seed or step count differ).
    """
    out_a, out_b = Path(out_a), Path(out_b)
    config_a, config_b = read_study_config(out_a), read_study_config(out_b)
    if config_a.seed != config_b.seed or config_a.steps != config_b.steps:
        raise ValueError("the studies must share the master seed and the step count to be paired")
    a, b = folder_study(config_a, out_a), folder_study(config_b, out_b)
    pairs = [(s, m) for s in a.scenes if s in b.scenes for m in a.methods if m in b.methods]
    lines = [f"# Paired comparison: A = `{out_a}` minus B = `{out_b}`", "",
             f"Settings that differ (A vs B): {_differences(config_a, config_b)}.", "",
             "| scene | method | metric | n | A - B [95 % t] | 95 % paired bootstrap | both intervals |",
             "|---|---|---|---|---|---|---|"]
    for scene, method in pairs:
        metrics = NOISE_METRICS if method == NOISE_METHOD else COMPARED_METRICS
        for metric in metrics:
            d = paired_difference(a.trial_values(scene, method, metric), b.trial_values(scene, method, metric),
                                  (scene, method, "B", metric))
            lines.append(f"| {Path(scene).stem} | {method} | {metric} | {d.t.n} | {format_interval(d.t)} | "
                         f"[{format_number(d.bootstrap_lo)}, {format_number(d.bootstrap_hi)}] | "
                         f"{_DIRECTION.get(verdict(d), verdict(d))} |")
    lines += ["", "q*: over the trials where both proposed a q* at step 0 (definitions in "
              "`bro_console.experiments.compare`).", "",
              "| scene | method | trials | same first q* | same q*, every running step | identical q* runs |",
              "|---|---|---|---|---|---|"]
    for scene, method in pairs:
        q = q_star_agreement(a, b, scene, method)
        share = q.steps_same / q.steps_compared if q.steps_compared else float("nan")
        lines.append(f"| {Path(scene).stem} | {method} | {q.trials} | {q.first_same} / {q.trials} | "
                     f"{q.steps_same} / {q.steps_compared} ({format_number(share, 2)}) | {q.identical_runs} / {q.trials} |")
    return "\n".join(lines) + "\n"
