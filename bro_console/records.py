"""What one dissection session and each of its steps leave behind (the session store's unit of record).

A :class:`StepRecord` is everything needed to inspect, replay or resume step t of Algorithm 1 without
re-running it: the observed cloud P_t, the ensemble's class probabilities, the data set D_t fed to the
SBHM, the SBHM state after the update, the predictive (mu_f, Sigma_f), the proposals (q*, retraction
plane, incision candidates), the operator's decisions, per-stage timings, the driver's state, the
metrics and the random generator's state. Every array is validated here, once, at construction, so the
store and the console can trust a record.

This module sits at the bottom of the package (it imports nothing of bro_console but its version), so
the loop that writes records and the store that keeps them both depend on it, not on each other.

Index conventions: N query points (indices into the session's ``query_points``), N_e ensemble members,
classes (0 not attached, 1 attached, 2 occluded) as in SPEC section 3.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from bro_console import __version__

DecisionKind = Literal["approve", "override", "revert", "skip", "pause", "stop"]
"""What an operator (or the autonomous mode) decided at a gate."""

DECISION_KINDS: tuple[DecisionKind, ...] = ("approve", "override", "revert", "skip", "pause", "stop")
"""Operator decisions at a gate (issue 5); an autonomous run records ``approve`` by ``"autonomous"``."""

Gate = Literal["retraction", "incision", "cut"]
"""A gate's name."""

GATES: tuple[Gate, ...] = ("retraction", "incision", "cut")
"""The approval gates of a step, in the order a step reaches them: retract to expose q*, then incise the
candidates the updated map proposes; on an arm that cannot cut (the dVRK) the approved incision is then
made by hand and the operator confirms it at the "cut" gate ("approve": cut made, "skip": not cut)."""


def _json_text(value: Any, name: str) -> str:
    """Strict JSON (no NaN/inf) of ``value``; ValueError naming ``name`` if it cannot be encoded."""
    try:
        return json.dumps(value, allow_nan=False, sort_keys=True)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be JSON-serialisable without NaN/inf: {error}") from None


def _array(value: Any, name: str, *, ndim: int, kind: str = "fiu") -> np.ndarray:
    """``value`` as an ndarray of ``ndim`` dimensions whose dtype kind is in ``kind``, all finite."""
    array = np.asarray(value)
    if array.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {array.shape}")
    if array.dtype.kind not in kind:
        raise ValueError(f"{name} must have a dtype of kind {kind!r}, got {array.dtype}")
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        bad = np.argwhere(~np.isfinite(array))[0]
        raise ValueError(f"{name} must be finite, got {array[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
    return array


def _optional_fraction(value: float | None, name: str) -> float | None:
    if value is None:
        return None
    if not (isinstance(value, (int, float, np.floating, np.integer)) and 0.0 <= float(value) <= 1.0):
        raise ValueError(f"{name} must be None or a number in [0, 1], got {value!r}")
    return float(value)


@dataclass(frozen=True, eq=False)
class SessionInfo:
    """The session row: what was run, with which settings and which code.

    Attributes:
        scene: scene name (e.g. ``"box"``) or a description of the real setup.
        settings: run settings (acquisition, eps, SBHM gamma and prior, EM iterations, incision preset,
            gate mode, ...); JSON-serialisable.
        seed: the run's seed, 0 <= seed < 2**63.
        robot_backend: ``"sim"``, ``"dvrk"``, ...
        query_points: (N, 2) or (N, 3) float64, metres, scene frame; the grid Q, or None if not fixed.
        code_version: ``bro_console.__version__`` of the code that created the session.
        git_commit: commit of that code (``"<sha>"`` or ``"<sha>-dirty"``); the store fills it in when None.
        created_s: creation time, seconds since the epoch.
    """

    scene: str
    settings: dict[str, Any]
    seed: int
    robot_backend: str
    query_points: np.ndarray | None = None
    code_version: str = __version__
    git_commit: str | None = None
    created_s: float = field(default_factory=time.time)

    def __post_init__(self) -> None:
        for name in ("scene", "robot_backend", "code_version"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"SessionInfo.{name} must be a non-empty string, got {getattr(self, name)!r}")
        if not isinstance(self.settings, dict):
            raise ValueError(f"SessionInfo.settings must be a dict, got {type(self.settings).__name__}")
        _json_text(self.settings, "SessionInfo.settings")
        if not isinstance(self.seed, (int, np.integer)) or not 0 <= int(self.seed) < 2**63:
            raise ValueError(f"SessionInfo.seed must be an integer in [0, 2**63), got {self.seed!r}")
        if self.query_points is not None:
            points = _array(self.query_points, "SessionInfo.query_points", ndim=2, kind="f")
            if points.shape[1] not in (2, 3) or len(points) == 0:
                raise ValueError(f"SessionInfo.query_points must have shape (N, 2) or (N, 3), got {points.shape}")
            object.__setattr__(self, "query_points", points)


@dataclass(frozen=True, eq=False)
class LabelCounts:
    """The data set D_t fed to the SBHM update, aggregated per location (SPEC section 2).

    Row i says: ``total[i]`` labels were observed at ``points[i]``, ``ones[i]`` of them "attached".
    The raw D (one row per (query point, member) label) is the case ``total == 1``; see
    :meth:`from_labels`. Both forms give the same SBHM posterior.

    Attributes:
        points: (m, 2) or (m, 3) float64, metres, scene frame.
        ones: (m,) int64, number of label-1 observations, 0 <= ones <= total.
        total: (m,) int64, number of observations, >= 1.
    """

    points: np.ndarray
    ones: np.ndarray
    total: np.ndarray

    def __post_init__(self) -> None:
        points = _array(self.points, "LabelCounts.points", ndim=2, kind="f")
        if points.shape[1] not in (2, 3):
            raise ValueError(f"LabelCounts.points must have shape (m, 2) or (m, 3), got {points.shape}")
        ones = _array(self.ones, "LabelCounts.ones", ndim=1, kind="iu")
        total = _array(self.total, "LabelCounts.total", ndim=1, kind="iu")
        if ones.shape != (len(points),) or total.shape != (len(points),):
            raise ValueError(
                f"LabelCounts.ones and .total must have shape ({len(points)},), got {ones.shape} and {total.shape}"
            )
        if np.any(total < 1) or np.any(ones < 0) or np.any(ones > total):
            raise ValueError("LabelCounts must have total >= 1 and 0 <= ones <= total in every row")
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "ones", ones)
        object.__setattr__(self, "total", total)

    @classmethod
    def from_labels(cls, points: np.ndarray, labels: np.ndarray) -> "LabelCounts":
        """Raw D: points (m, 2|3) metres with labels (m,) in {0, 1}, one observation per row."""
        labels = np.asarray(labels)
        if labels.ndim != 1 or not np.isin(labels, (0, 1)).all():
            raise ValueError("labels must be a 1-D array of 0s and 1s")
        return cls(np.asarray(points, dtype=np.float64), labels.astype(np.int64), np.ones(len(labels), np.int64))


@dataclass(frozen=True, eq=False)
class Proposal:
    """What the method proposed at this step (what the operator changed is in the decisions' payloads).

    Attributes:
        acquisition_index: index of q* in the query points, or None when nothing is proposed (last step).
        plane: (3,) float64 (a, b, c) of the retraction plane a x + b y = c (lifted side a x + b y >= c),
            metres, scene frame; None together with ``acquisition_index``.
        incision_indices: (k,) int64, distinct indices of the incision candidates (k may be 0).
    """

    acquisition_index: int | None
    plane: np.ndarray | None
    incision_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        if self.acquisition_index is not None and not isinstance(self.acquisition_index, (int, np.integer)):
            raise ValueError(f"Proposal.acquisition_index must be an int or None, got {self.acquisition_index!r}")
        if (self.acquisition_index is None) != (self.plane is None):
            raise ValueError("Proposal.acquisition_index and Proposal.plane must be both set or both None")
        if self.plane is not None:
            plane = _array(self.plane, "Proposal.plane", ndim=1, kind="f").astype(np.float64, copy=False)
            if plane.shape != (3,) or plane[0] == 0.0 and plane[1] == 0.0:
                raise ValueError(f"Proposal.plane must be (a, b, c) with (a, b) != 0, got {plane}")
            object.__setattr__(self, "plane", plane)
            object.__setattr__(self, "acquisition_index", int(self.acquisition_index))  # type: ignore[arg-type]
        incision = _array(self.incision_indices, "Proposal.incision_indices", ndim=1, kind="iu")
        if len(np.unique(incision)) != len(incision):
            raise ValueError("Proposal.incision_indices must be distinct")
        object.__setattr__(self, "incision_indices", incision.astype(np.int64, copy=False))

    def check_indices(self, n_query: int) -> None:
        """ValueError unless every index is a valid query-point index (0 <= i < n_query)."""
        if self.acquisition_index is not None and not 0 <= self.acquisition_index < n_query:
            raise ValueError(f"Proposal.acquisition_index {self.acquisition_index} is not in [0, {n_query})")
        if len(self.incision_indices) and not (
            self.incision_indices.min() >= 0 and self.incision_indices.max() < n_query
        ):
            raise ValueError(f"Proposal.incision_indices must lie in [0, {n_query})")


@dataclass(frozen=True)
class OperatorDecision:
    """One decision at one gate.

    Attributes:
        gate: one of :data:`GATES`.
        kind: one of :data:`DECISION_KINDS`.
        operator: who decided: a console client id / name, or ``"autonomous"``.
        payload: JSON-serialisable details (an override's q* / plane / incision indices, a reason).
        time_s: when it was applied (the loop took it), seconds since the epoch.
        sent_s: when it was sent (the click reached the console), seconds since the epoch; None in files
            written before it was stored.
    """

    gate: str
    kind: str
    operator: str
    payload: dict[str, Any] = field(default_factory=dict)
    time_s: float = field(default_factory=time.time)
    sent_s: float | None = None

    def __post_init__(self) -> None:
        if self.gate not in GATES:
            raise ValueError(f"OperatorDecision.gate must be one of {GATES}, got {self.gate!r}")
        if self.kind not in DECISION_KINDS:
            raise ValueError(f"OperatorDecision.kind must be one of {DECISION_KINDS}, got {self.kind!r}")
        if not isinstance(self.operator, str) or not self.operator:
            raise ValueError(f"OperatorDecision.operator must be a non-empty string, got {self.operator!r}")
        if not isinstance(self.payload, dict):
            raise ValueError("OperatorDecision.payload must be a dict")
        _json_text(self.payload, "OperatorDecision.payload")
        if not math.isfinite(self.time_s):
            raise ValueError("OperatorDecision.time_s must be finite")
        if self.sent_s is not None and not math.isfinite(self.sent_s):
            raise ValueError("OperatorDecision.sent_s must be None or finite")

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form (the inverse of ``OperatorDecision(**d)``; ``sent_s`` only when known, so a file
        without it reads as it was written)."""
        data = {"gate": self.gate, "kind": self.kind, "operator": self.operator, "payload": self.payload,
                "time_s": self.time_s}
        return data if self.sent_s is None else {**data, "sent_s": self.sent_s}


@dataclass(frozen=True)
class StepMetrics:
    """Per-step metrics (SPEC sections 4 and 6), None where unknown (e.g. on a real robot).

    Attributes:
        auprc: AUPRC of mu_f against y_t, in [0, 1].
        discs_left: attachment discs still attached.
        incision_accuracy: fraction of incision candidates inside a disc attached at this step, radius
            expanded by 5 mm, in [0, 1].
        incision_accuracy_any_disc: the same against every original disc of the scene (cut or not).
    """

    auprc: float | None = None
    discs_left: int | None = None
    incision_accuracy: float | None = None
    incision_accuracy_any_disc: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "auprc", _optional_fraction(self.auprc, "StepMetrics.auprc"))
        for name in ("incision_accuracy", "incision_accuracy_any_disc"):
            object.__setattr__(self, name, _optional_fraction(getattr(self, name), f"StepMetrics.{name}"))
        if self.discs_left is not None:
            if not isinstance(self.discs_left, (int, np.integer)) or self.discs_left < 0:
                raise ValueError(f"StepMetrics.discs_left must be None or an int >= 0, got {self.discs_left!r}")
            object.__setattr__(self, "discs_left", int(self.discs_left))


def rng_state(rng: np.random.Generator) -> dict[str, Any]:
    """JSON-safe copy of a Generator's bit-generator state (restore with :func:`restore_rng`)."""
    return json.loads(_json_text(rng.bit_generator.state, "rng state"))


def restore_rng(state: dict[str, Any]) -> np.random.Generator:
    """A Generator that continues exactly where the one whose :func:`rng_state` was taken left off."""
    name = state.get("bit_generator") if isinstance(state, dict) else None
    bit_generator_class = getattr(np.random, str(name), None)
    if not (isinstance(bit_generator_class, type) and issubclass(bit_generator_class, np.random.BitGenerator)):
        raise ValueError(f"rng state names no numpy bit generator: {name!r}")
    bit_generator = bit_generator_class()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


@dataclass(frozen=True, eq=False)
class RetractionChoice:
    """A retraction: the acquisition point q* it exposes and its plane.

    Attributes:
        q_star_index: index of q* in the query points.
        plane: (3,) float64 (a, b, c), unit (a, b), the plane a x + b y = c (lifted side >= c), metres.
    """

    q_star_index: int
    plane: np.ndarray

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not isinstance(self.q_star_index, (int, np.integer)) or self.q_star_index < 0:
            raise ValueError(f"{name}.q_star_index must be an int >= 0, got {self.q_star_index!r}")
        plane = _array(self.plane, f"{name}.plane", ndim=1, kind="f").astype(np.float64, copy=False)
        if plane.shape != (3,) or (plane[0] == 0.0 and plane[1] == 0.0):
            raise ValueError(f"{name}.plane must be (a, b, c) with (a, b) != 0, got {plane}")
        object.__setattr__(self, "q_star_index", int(self.q_star_index))
        object.__setattr__(self, "plane", plane)


@dataclass(frozen=True, eq=False)
class ExecutedRetraction(RetractionChoice):
    """The retraction step t carried out (after any operator override), as opposed to the one the
    planner proposed (``StepRecord.planned``) and to the proposal for step t + 1 (``StepRecord.proposal``).

    Attributes:
        performed: False when the arm did not move (the operator skipped the retraction, or the plane
            lifted no observed tissue so q* was already in view).
    """

    performed: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "performed", bool(self.performed))


def _optional_mask(value: np.ndarray | None, name: str, n: int, kind: str) -> np.ndarray | None:
    if value is None:
        return None
    array = _array(value, name, ndim=1, kind=kind)
    if array.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {array.shape}")
    return array


@dataclass(frozen=True, eq=False)
class StepRecord:
    """Everything step t of the loop produced (Algorithm 1), after the SBHM update.

    Attributes:
        index: step index t, 0-based; a session's steps are 0, 1, 2, ... with no gaps.
        cloud: (n, 3) float, metres, scene frame: the observed (segmented) cloud P_t; n may be 0.
        probabilities: (N_e, N, 3) float in [0, 1], each member's p(not attached, attached, occluded)
            at each query point; rows sum to 1.
        observations: the data set D_t given to the SBHM update.
        sbhm_state: ``SBHM.to_dict()`` after the update: arrays and numbers, all finite, with ``mean`` (d,)
            and ``precision`` (d, d) (d = M + 1), or, for a map updated by the local solver (issue 25), its
            pseudo-observations ``data_points`` (u, D), ``data_weights`` (u,) and ``data_targets`` (u,).
        mu_f: (N,) float in [0, 1], predictive p(y = 1 | q) at the query points.
        sigma_f: (N, N) float, Monte-Carlo covariance of f at the query points, or (N,) float, the marginal
            variances alone (a map updated by the local solver; :attr:`marginal_variances` reads either).
        proposal: what this step proposed: its incision candidates, and q*_{t+1} and the plane of the
            NEXT step's retraction (None at the last step); what this step executed is ``executed``.
        rng_state: state of the step's acquisition generator, seeded by (seed, t, "acquire") before any
            draw (:func:`rng_state`). Every random choice of a step comes from generators seeded by
            (seed, step, purpose), so a resumed run needs no stored generator state; this one is kept
            so that the random baseline's draw can be checked.
        decisions: the operator's decisions at this step's gates, in order.
        timings_s: seconds per stage (``"classify"``, ``"update"``, ...), finite and >= 0.
        driver_state: JSON-serialisable driver state (pose, jaw, faults, ...).
        metrics: AUPRC, discs left, incision accuracy where known.
        cloud_colors: (n, 3) uint8 RGB of the cloud's points, or None.
        planned: the retraction the planner proposed at this step's gate, before any operator override
            (what the operator was first shown), or None (old sessions).
        executed: the retraction this step carried out (q*_t and its plane), or None (old sessions).
        executed_incision: (k,) int64, the query points actually cut at this step (None: no cut was
            made; the candidates proposed are ``proposal.incision_indices``).
        visible: (N,) bool, the query points the ensemble saw (ensemble-mean p(occluded) <= 0.5).
        cut: (N,) bool, every query point cut so far, this step's incision included.
        acquisition: the acquisition function that chose ``proposal``'s q* ("" when unknown).
        acquisition_values: (N,) float, that function's values on the grid (zeros at the last step).
        em_iterations: EM iterations the SBHM update ran.
        truth: (N,) int {0, 1}, the simulator's attachment map y_t before the incision (None on a robot).
        truth_visible: (N,) bool, the query points the camera saw (ray cast, arm occluding; None on a robot).
        q_star_exposed: whether this step's retraction exposed its q* (``executed.q_star_index``), judged
            from the ensemble's occlusion mask on this step's observation
            (:func:`bro_console.core.exposure.judge_exposure`); None when no retraction was approved, or
            in sessions recorded before issue 21.
        exposure_failures: (k, 3) int64, the exposure failures the loop remembers after this step, rows
            (q*, plane family index, step) (:class:`bro_console.core.exposure.ExposureMemory`); None in
            older sessions.
        created_s: when the step finished, seconds since the epoch.
    """

    index: int
    cloud: np.ndarray
    probabilities: np.ndarray
    observations: LabelCounts
    sbhm_state: dict[str, np.ndarray | float | int]
    mu_f: np.ndarray
    sigma_f: np.ndarray
    proposal: Proposal
    rng_state: dict[str, Any]
    decisions: tuple[OperatorDecision, ...] = ()
    timings_s: dict[str, float] = field(default_factory=dict)
    driver_state: dict[str, Any] = field(default_factory=dict)
    metrics: StepMetrics = field(default_factory=StepMetrics)
    cloud_colors: np.ndarray | None = None
    planned: RetractionChoice | None = None
    executed: ExecutedRetraction | None = None
    executed_incision: np.ndarray | None = None
    visible: np.ndarray | None = None
    cut: np.ndarray | None = None
    acquisition: str = ""
    acquisition_values: np.ndarray | None = None
    em_iterations: int | None = None
    truth: np.ndarray | None = None
    truth_visible: np.ndarray | None = None
    q_star_exposed: bool | None = None
    exposure_failures: np.ndarray | None = None
    created_s: float = field(default_factory=time.time)

    def __post_init__(self) -> None:
        if not isinstance(self.index, (int, np.integer)) or self.index < 0:
            raise ValueError(f"StepRecord.index must be an int >= 0, got {self.index!r}")
        object.__setattr__(self, "index", int(self.index))
        cloud = _array(self.cloud, "StepRecord.cloud", ndim=2, kind="f")
        if cloud.shape[1] != 3:
            raise ValueError(f"StepRecord.cloud must have shape (n, 3), got {cloud.shape}")
        if self.cloud_colors is not None:
            colors = _array(self.cloud_colors, "StepRecord.cloud_colors", ndim=2, kind="u")
            if colors.shape != cloud.shape or colors.dtype != np.uint8:
                raise ValueError(f"StepRecord.cloud_colors must be uint8 of shape {cloud.shape}, got "
                                 f"{colors.dtype} {colors.shape}")
        probabilities = _array(self.probabilities, "StepRecord.probabilities", ndim=3, kind="f")
        n_members, n_query, n_classes = probabilities.shape
        if n_members < 1 or n_query < 1 or n_classes != 3:
            raise ValueError(f"StepRecord.probabilities must have shape (N_e, N, 3), got {probabilities.shape}")
        if probabilities.min() < 0.0 or probabilities.max() > 1.0:
            raise ValueError("StepRecord.probabilities must lie in [0, 1]")
        if not np.allclose(probabilities.sum(axis=2), 1.0, atol=1e-3):
            raise ValueError("StepRecord.probabilities must sum to 1 over the class axis")
        if not isinstance(self.observations, LabelCounts):
            raise ValueError("StepRecord.observations must be a LabelCounts")
        self._check_sbhm_state()
        mu_f = _array(self.mu_f, "StepRecord.mu_f", ndim=1, kind="f")
        if mu_f.shape != (n_query,) or mu_f.min() < 0.0 or mu_f.max() > 1.0:
            raise ValueError(f"StepRecord.mu_f must have shape ({n_query},) with values in [0, 1], got {mu_f.shape}")
        sigma_f = _array(self.sigma_f, "StepRecord.sigma_f", ndim=np.ndim(self.sigma_f), kind="f")
        if sigma_f.shape not in ((n_query, n_query), (n_query,)):
            raise ValueError(f"StepRecord.sigma_f must have shape ({n_query}, {n_query}) or ({n_query},), got "
                             f"{sigma_f.shape}")
        if not isinstance(self.proposal, Proposal):
            raise ValueError("StepRecord.proposal must be a Proposal")
        self.proposal.check_indices(n_query)
        if not isinstance(self.rng_state, dict) or "bit_generator" not in self.rng_state:
            raise ValueError("StepRecord.rng_state must be a Generator's bit_generator.state (see rng_state())")
        _json_text(self.rng_state, "StepRecord.rng_state")
        object.__setattr__(self, "decisions", tuple(self.decisions))
        if not all(isinstance(d, OperatorDecision) for d in self.decisions):
            raise ValueError("StepRecord.decisions must be OperatorDecision instances")
        for stage, seconds in self.timings_s.items():
            if not isinstance(stage, str) or not isinstance(seconds, (int, float)) or not 0 <= seconds < math.inf:
                raise ValueError(f"StepRecord.timings_s[{stage!r}] must be a finite number >= 0, got {seconds!r}")
        _json_text(self.driver_state, "StepRecord.driver_state")
        if not isinstance(self.metrics, StepMetrics):
            raise ValueError("StepRecord.metrics must be a StepMetrics")
        self._check_step_details(n_query)
        if not math.isfinite(self.created_s):
            raise ValueError("StepRecord.created_s must be finite")
        for name, value in (("cloud", cloud), ("probabilities", probabilities), ("mu_f", mu_f), ("sigma_f", sigma_f)):
            object.__setattr__(self, name, value)

    def _check_step_details(self, n_query: int) -> None:
        if self.executed is not None and not isinstance(self.executed, ExecutedRetraction):
            raise ValueError("StepRecord.executed must be an ExecutedRetraction or None")
        if self.planned is not None and not isinstance(self.planned, RetractionChoice):
            raise ValueError("StepRecord.planned must be a RetractionChoice or None")
        for name in ("planned", "executed"):
            choice = getattr(self, name)
            if choice is not None and choice.q_star_index >= n_query:
                raise ValueError(f"StepRecord.{name}.q_star_index {choice.q_star_index} is not in [0, {n_query})")
        if self.executed_incision is not None:
            cut = _array(self.executed_incision, "StepRecord.executed_incision", ndim=1, kind="iu")
            if len(cut) and (cut.min() < 0 or cut.max() >= n_query):
                raise ValueError(f"StepRecord.executed_incision must lie in [0, {n_query})")
            object.__setattr__(self, "executed_incision", cut.astype(np.int64, copy=False))
        for name, kind in (("visible", "b"), ("cut", "b"), ("truth_visible", "b"), ("truth", "iu"),
                           ("acquisition_values", "f")):
            object.__setattr__(self, name, _optional_mask(getattr(self, name), f"StepRecord.{name}", n_query, kind))
        if self.truth is not None and not np.isin(self.truth, (0, 1)).all():
            raise ValueError("StepRecord.truth must hold only 0 and 1")
        if self.q_star_exposed is not None:
            object.__setattr__(self, "q_star_exposed", bool(self.q_star_exposed))
        if self.exposure_failures is not None:
            failures = _array(self.exposure_failures, "StepRecord.exposure_failures", ndim=2, kind="iu")
            if failures.shape[1] != 3 or (len(failures) and (failures[:, 0].min() < 0 or failures[:, 0].max() >= n_query)):
                raise ValueError(f"StepRecord.exposure_failures must be (k, 3) rows (q* in [0, {n_query}), kind, step)")
            object.__setattr__(self, "exposure_failures", failures.astype(np.int64, copy=False))
        if not isinstance(self.acquisition, str):
            raise ValueError(f"StepRecord.acquisition must be a string, got {self.acquisition!r}")
        if self.em_iterations is not None:
            if not isinstance(self.em_iterations, (int, np.integer)) or self.em_iterations < 0:
                raise ValueError(f"StepRecord.em_iterations must be None or an int >= 0, got {self.em_iterations!r}")
            object.__setattr__(self, "em_iterations", int(self.em_iterations))

    def _check_sbhm_state(self) -> None:
        state = self.sbhm_state
        dense = isinstance(state, dict) and "mean" in state and "precision" in state
        pseudo = isinstance(state, dict) and all(k in state for k in ("data_points", "data_weights", "data_targets"))
        if not (dense or pseudo):
            raise ValueError("StepRecord.sbhm_state must be SBHM.to_dict() with 'mean' and 'precision' or with "
                             "'data_points', 'data_weights' and 'data_targets'")
        for key, value in state.items():
            if not isinstance(key, str) or not key.isidentifier():
                raise ValueError(f"StepRecord.sbhm_state keys must be identifiers, got {key!r}")
            _array(value, f"StepRecord.sbhm_state[{key!r}]", ndim=np.ndim(value), kind="biuf")
        if dense:
            mean, precision = np.shape(state["mean"]), np.shape(state["precision"])
            if len(mean) != 1 or precision != (mean[0], mean[0]):
                raise ValueError(f"StepRecord.sbhm_state has mean {mean} and precision {precision}; expected (d,), (d, d)")
        if pseudo:
            points, weights, targets = (np.shape(state[k]) for k in ("data_points", "data_weights", "data_targets"))
            if len(points) != 2 or weights != (points[0],) or targets != (points[0],):
                raise ValueError(f"StepRecord.sbhm_state has data_points {points}, data_weights {weights} and "
                                 f"data_targets {targets}; expected (u, D), (u,), (u,)")

    @property
    def marginal_variances(self) -> np.ndarray:
        """(N,) diag Sigma_f, whether the record holds the N x N covariance or the marginal variances alone."""
        return np.diag(self.sigma_f).copy() if self.sigma_f.ndim == 2 else self.sigma_f.copy()

    @property
    def total_seconds(self) -> float:
        """Sum of the per-stage timings."""
        return float(sum(self.timings_s.values()))


@dataclass(frozen=True)
class StoredSession:
    """A session row as a store lists it: its id, what was run, how many steps are committed."""

    id: int
    info: SessionInfo
    n_steps: int
    updated_s: float


class StepStore(Protocol):
    """What the loop (and a front end reading older steps) needs of a session store
    (:class:`bro_console.store.SessionStore` implements it)."""

    def create_session(self, info: SessionInfo) -> int:
        """Insert a session row; its id."""
        ...

    def session(self, session_id: int) -> StoredSession:
        """The session row (LookupError if there is none)."""
        ...

    def append_step(self, session_id: int, record: StepRecord) -> None:
        """Write ``record`` as the session's next step, atomically."""
        ...

    def last_step(self, session_id: int) -> StepRecord | None:
        """The last committed step, or None."""
        ...

    def step(self, session_id: int, index: int) -> StepRecord:
        """Committed step ``index`` (LookupError if there is none)."""
        ...
