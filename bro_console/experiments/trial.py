"""Run one unit (scene, trial, method) headless and turn its step records into CSV rows.

Per step t (SPEC sections 4 and 6; the loop's metrics are taken against y_t before the step's incision).
Notation: y_t (N,) in {0, 1} the attachment truth; p_e(c | q) member e's class probabilities (classes
0 not attached, 1 attached, 2 occluded), N_e members; V_c = {q : mean_e p_e(2 | q) <= 0.5} the points the
classifier deems visible (non-occluded); V_r the points a ray cast from the camera reaches at
observation time (the arm occludes too). AUPRC(S) is the average precision of a score over the points
of S (:func:`bro_console.core.metrics.auprc`, equal to ``sklearn.metrics.average_precision_score``;
1 when no point of S is attached). Every AUPRC over a subset S is NaN at a step where attachments
exist but none lies in S (no positive to rank).

* ``auprc``: AUPRC of the SBHM's mu_f over all query points (the paper's metric);
* ``auprc_visible``: AUPRC of mu_f over V_c;
* ``auprc_visible_truth``: AUPRC of mu_f over V_r;
* ``auprc_raw``: AUPRC over V_c of the raw classifier's hard label
  h(q) = 1[argmax_c pbar(c | q) = 1], pbar = (1 / N_e) sum_e p_e, scored 0 / 1 (ties broken as
  average precision does: all points of one score enter at one threshold). For the noise study's single
  noisy member (N_e = 1) h is that member's class, the label the SBHM is fed, which is the paper's raw
  baseline ("the raw classifier outputs ... over non-occluded points"). For an ensemble we take the
  argmax of the mean probabilities (the ensemble's predicted class), not a majority of member votes;
* ``auprc_raw_truth``: AUPRC of h over V_r;
* ``auprc_raw_soft``: AUPRC over V_c of the continuous pbar(1 | q) (for the single member its noisy
  p(attached)): a stronger baseline than the paper's, since it keeps the logit ranking the SBHM never sees;
  ``auprc_raw_soft_truth``: the same over V_r;
* ``member_tp`` / ``member_fp`` / ``member_fn``: each member's argmax == "attached" against y_t over V_c,
  summed over members (an in-loop precision / recall of the ensemble);
* ``incision_candidates``; ``incision_accuracy``: fraction of the candidates within 5 mm of the radius of
  a disc still attached at t; ``incision_accuracy_any_disc``: the same against every original disc of the
  scene, cut or not (SPEC section 4: the paper's "an attachment disk" reads either way); both NaN without
  candidates;
* ``q_star``: index of the query point q* the acquisition chose at t from the updated map (the next
  retraction's), -1 at the last step (nothing proposed);
* ``discs_left``, ``seconds`` (the step's summed stage timings), ``visible_points`` (|V_c|);
* ``retraction_q_star``: the q* this step's retraction targeted (the previous row's ``q_star``; step 0's is
  the random initial one), -1 when none was executed;
* ``q_star_exposed``: the loop's own judgement whether that retraction exposed it (1 / 0; -1 unknown):
  q* in V_c on this step's observation (:func:`bro_console.core.exposure.judge_exposure`);
  ``q_star_exposed_truth``: the same by the ray cast, q* in V_r (what scores the judgement).

A dissection that ends early because nothing is attached is padded to ``steps`` rows with every AUPRC 1.0
(the paper's convention for "nothing attached") and ``carried = 1``, so trials average over equal lengths.
"""

from __future__ import annotations

import math
import time
import traceback
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from bro_console.core.metrics import auprc
from bro_console.experiments.config import NOISE_METHOD, ClassifierSource, TrialUnit

ATTACHED = 1


def record_masks(record: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The per-point ground truth a simulated step record carries (the only place that reads them).

    Returns:
        (y_t (N,) int64, V_c (N,) bool: the classifier's non-occluded points, V_r (N,) bool: the ray-cast
        visible points), notation of the module docstring.
    """
    if record.truth is None or record.visible is None or record.truth_visible is None:
        raise ValueError(f"step {record.index} carries no simulation truth (not a simulated session?)")
    return (np.asarray(record.truth).astype(np.int64), np.asarray(record.visible, dtype=bool),
            np.asarray(record.truth_visible, dtype=bool))


@dataclass(frozen=True)
class StepRow:
    """One row of ``steps.csv`` (column meanings in the module docstring)."""

    scene: str
    trial: int
    method: str
    seed: int
    step: int
    auprc: float
    auprc_visible: float
    auprc_raw: float
    auprc_raw_soft: float
    auprc_visible_truth: float
    auprc_raw_truth: float
    auprc_raw_soft_truth: float
    discs_left: int
    incision_candidates: int
    incision_accuracy: float
    incision_accuracy_any_disc: float
    q_star: int
    seconds: float
    visible_points: int
    member_tp: int
    member_fp: int
    member_fn: int
    carried: int
    retraction_q_star: int = -1
    q_star_exposed: int = -1
    q_star_exposed_truth: int = -1


COLUMNS = tuple(f.name for f in fields(StepRow))

_ADDED_IN_ISSUE_16 = ("auprc_visible_truth", "auprc_raw_truth", "auprc_raw_soft_truth", "incision_accuracy_any_disc")


def upgrade_row(data: dict[str, Any]) -> dict[str, Any]:
    """A row stored before issue 16 in today's columns: its ``auprc_raw`` was the soft score, so it moves
    to ``auprc_raw_soft``; the columns it never measured are NaN (``q_star`` -1). Rows stored before issue
    21 have no exposure columns: they read -1 (unknown). Newer rows pass unchanged."""
    if "auprc_raw_soft" in data:
        return data
    return {**data, **{name: math.nan for name in _ADDED_IN_ISSUE_16}, "auprc_raw_soft": data["auprc_raw"],
            "auprc_raw": math.nan, "q_star": -1}


@dataclass(frozen=True)
class TrialResult:
    """A finished unit: its rows, or the error that stopped it (rows up to the failure are kept).

    Attributes:
        key: the unit's key (``TrialUnit.key``).
        rows: one :class:`StepRow` per step (padded to the study's step count when finished early).
        status: "ok", "fault" (the loop refused a step; ``error`` says why) or "error" (an exception).
        error: "" or the reason.
        wall_s: wall time of the unit, seconds (scene build, classifier load and the dissection).
    """

    key: str
    rows: list[StepRow] = field(default_factory=list)
    status: str = "ok"
    error: str = ""
    wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {
            "key": self.key, "status": self.status, "error": self.error, "wall_s": self.wall_s,
            "rows": [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(r).items()}
                     for r in self.rows],
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "TrialResult":
        """Inverse of :meth:`to_json`; rows written before issue 16 are read through :func:`upgrade_row`."""
        rows = [StepRow(**upgrade_row({k: (math.nan if v is None else v) for k, v in r.items()})) for r in data["rows"]]
        return cls(data["key"], rows, data["status"], data["error"], float(data["wall_s"]))


def _counts(probabilities: np.ndarray, truth: np.ndarray, visible: np.ndarray) -> tuple[int, int, int]:
    said_attached = probabilities[:, visible].argmax(axis=2) == ATTACHED  # (N_e, n_visible)
    attached = truth[visible].astype(bool)[None, :]
    return (int(np.sum(said_attached & attached)), int(np.sum(said_attached & ~attached)),
            int(np.sum(~said_attached & attached)))


def subset_auprc(truth: np.ndarray, scores: np.ndarray, subset: np.ndarray) -> float:
    """AUPRC of ``scores`` over the points of ``subset``; NaN when attachments exist but none lies in it."""
    if truth.any() and not truth[subset].any():
        return math.nan
    return auprc(truth[subset], scores[subset])


def hard_label(probabilities: np.ndarray) -> np.ndarray:
    """(N,) float 0 / 1: 1 where the argmax of the members' mean probabilities (N_e, N, 3) is "attached"."""
    return (probabilities.mean(axis=0).argmax(axis=1) == ATTACHED).astype(np.float64)


def _fraction(value: float | None) -> float:
    return math.nan if value is None else float(value)


def step_row(unit: TrialUnit, record: Any) -> StepRow:
    """The CSV row of one committed :class:`~bro_console.loop.records.StepRecord`."""
    truth, visible, truth_visible = record_masks(record)
    soft = record.probabilities[:, :, ATTACHED].mean(axis=0)
    hard = hard_label(record.probabilities)
    tp, fp, fn = _counts(record.probabilities, truth, visible)
    q_star = record.proposal.acquisition_index
    return StepRow(
        scene=unit.scene, trial=unit.trial, method=unit.method, seed=unit.seed, step=record.index,
        auprc=float(record.metrics.auprc),
        auprc_visible=subset_auprc(truth, record.mu_f, visible),
        auprc_raw=subset_auprc(truth, hard, visible),
        auprc_raw_soft=subset_auprc(truth, soft, visible),
        auprc_visible_truth=subset_auprc(truth, record.mu_f, truth_visible),
        auprc_raw_truth=subset_auprc(truth, hard, truth_visible),
        auprc_raw_soft_truth=subset_auprc(truth, soft, truth_visible),
        discs_left=int(record.metrics.discs_left),
        incision_candidates=int(record.proposal.incision_indices.size),
        incision_accuracy=_fraction(record.metrics.incision_accuracy),
        incision_accuracy_any_disc=_fraction(record.metrics.incision_accuracy_any_disc),
        q_star=-1 if q_star is None else int(q_star),
        seconds=record.total_seconds, visible_points=int(visible.sum()),
        member_tp=tp, member_fp=fp, member_fn=fn, carried=0,
        retraction_q_star=-1 if record.executed is None else record.executed.q_star_index,
        q_star_exposed=-1 if record.q_star_exposed is None else int(record.q_star_exposed),
        q_star_exposed_truth=-1 if record.executed is None or record.q_star_exposed is None
        else int(truth_visible[record.executed.q_star_index]),
    )


def carried_row(unit: TrialUnit, step: int) -> StepRow:
    """A padding row after the dissection finished (nothing attached: every AUPRC 1.0 by convention)."""
    return StepRow(
        scene=unit.scene, trial=unit.trial, method=unit.method, seed=unit.seed, step=step,
        auprc=1.0, auprc_visible=1.0, auprc_raw=1.0, auprc_raw_soft=1.0, auprc_visible_truth=1.0,
        auprc_raw_truth=1.0, auprc_raw_soft_truth=1.0, discs_left=0, incision_candidates=0, incision_accuracy=math.nan,
        incision_accuracy_any_disc=math.nan, q_star=-1, seconds=0.0, visible_points=0,
        member_tp=0, member_fp=0, member_fn=0, carried=1,
    )


_ENSEMBLES: dict[ClassifierSource, Any] = {}


def _classifier(unit: TrialUnit, source: ClassifierSource) -> Any:
    if unit.method == NOISE_METHOD:  # fresh noise generator per unit: its draws depend on the seed only
        return source.load(unit.config.logit_noise_std, noise_seed=unit.seed, single_member=True)
    if source not in _ENSEMBLES:  # one load per worker process
        _ENSEMBLES[source] = source.load()
    return _ENSEMBLES[source]


def run_unit(unit: TrialUnit, source: ClassifierSource) -> TrialResult:
    """Run one dissection to its end (nothing attached, or ``steps`` steps) and collect its rows.

    Never raises for a failing dissection: the failure is the result's ``status`` / ``error``.
    """
    from bro_console.loop.simulation import simulated_loop

    start = time.perf_counter()
    rows: list[StepRow] = []
    try:
        loop = simulated_loop(unit.scene, unit.seed, unit.loop_settings(), classifier=_classifier(unit, source))
        while not loop.finished and loop.step_index < unit.config.steps:
            outcome = loop.step()
            if outcome.record is None:
                return TrialResult(unit.key, rows, "fault", outcome.reason, time.perf_counter() - start)
            rows.append(step_row(unit, outcome.record))
    except Exception as error:  # a crash in one dissection must not take the study down
        message = f"{type(error).__name__}: {error}\n{traceback.format_exc(limit=4)}"
        return TrialResult(unit.key, rows, "error", message, time.perf_counter() - start)
    if rows and rows[-1].discs_left == 0:
        rows += [carried_row(unit, step) for step in range(len(rows), unit.config.steps)]
    return TrialResult(unit.key, rows, "ok", "", time.perf_counter() - start)
