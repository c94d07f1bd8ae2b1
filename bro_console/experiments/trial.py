"""Run one unit (scene, trial, method) headless and turn its step records into CSV rows.

Per step t (SPEC section 6; the loop's metrics are taken against y_t before the step's incision):

* ``auprc``: AUPRC of the SBHM's mu_f over all query points (the paper's metric);
* ``auprc_visible``: the same over the points the classifier deemed visible at t;
* ``auprc_raw``: AUPRC of the raw classifier over those visible points: the mean over members of
  p(attached) (for the noise study's single member, that member's noisy p(attached)); both visible
  AUPRCs are NaN at a step where attachments exist but none is visible (no positive to rank);
* ``member_tp`` / ``member_fp`` / ``member_fn``: each member's argmax == "attached" against y_t over the
  visible points, summed over members (an in-loop precision / recall of the ensemble);
* ``incision_candidates``, ``incision_accuracy`` (NaN without candidates), ``discs_left``, ``seconds``
  (the step's summed stage timings).

A dissection that ends early because nothing is attached is padded to ``steps`` rows with AUPRC 1.0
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
    discs_left: int
    incision_candidates: int
    incision_accuracy: float
    seconds: float
    visible_points: int
    member_tp: int
    member_fp: int
    member_fn: int
    carried: int


COLUMNS = tuple(f.name for f in fields(StepRow))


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
        rows = [StepRow(**{k: (math.nan if v is None else v) for k, v in r.items()}) for r in data["rows"]]
        return cls(data["key"], rows, data["status"], data["error"], float(data["wall_s"]))


def _counts(probabilities: np.ndarray, truth: np.ndarray, visible: np.ndarray) -> tuple[int, int, int]:
    said_attached = probabilities[:, visible].argmax(axis=2) == ATTACHED  # (N_e, n_visible)
    attached = truth[visible].astype(bool)[None, :]
    return (int(np.sum(said_attached & attached)), int(np.sum(said_attached & ~attached)),
            int(np.sum(~said_attached & attached)))


def _visible_auprc(truth: np.ndarray, scores: np.ndarray, visible: np.ndarray) -> float:
    """AUPRC over the visible points; NaN when attachments exist but none is visible (undefined there)."""
    if truth.any() and not truth[visible].any():
        return math.nan
    return auprc(truth[visible], scores[visible])


def step_row(unit: TrialUnit, record: Any) -> StepRow:
    """The CSV row of one committed :class:`~bro_console.loop.records.StepRecord`."""
    truth = np.asarray(record.extras["truth"]).astype(np.int64)
    visible = np.asarray(record.extras["visible"], dtype=bool)
    raw = record.probabilities[:, :, ATTACHED].mean(axis=0)
    tp, fp, fn = _counts(record.probabilities, truth, visible)
    accuracy = record.metrics.incision_accuracy
    return StepRow(
        scene=unit.scene, trial=unit.trial, method=unit.method, seed=unit.seed, step=record.index,
        auprc=float(record.metrics.auprc),
        auprc_visible=_visible_auprc(truth, record.mu_f, visible),
        auprc_raw=_visible_auprc(truth, raw, visible),
        discs_left=int(record.metrics.discs_left),
        incision_candidates=int(record.proposal.incision_indices.size),
        incision_accuracy=math.nan if accuracy is None else float(accuracy),
        seconds=record.total_seconds, visible_points=int(visible.sum()),
        member_tp=tp, member_fp=fp, member_fn=fn, carried=0,
    )


def carried_row(unit: TrialUnit, step: int) -> StepRow:
    """A padding row after the dissection finished (nothing attached: AUPRC 1.0 by convention)."""
    return StepRow(unit.scene, unit.trial, unit.method, unit.seed, step, 1.0, 1.0, 1.0, 0, 0, math.nan, 0.0,
                   0, 0, 0, 0, 1)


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
