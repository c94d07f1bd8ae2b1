"""The stages of one step of Algorithm 1: each a small function of its inputs returning a typed result.

No stage changes the loop's state: the SBHM is updated on a copy, the cut mask is returned, not set.
The sequencer (:class:`bro_console.loop.engine.DissectionLoop`) runs them in order and commits their
results in one place, after the step's record is stored. Stages that command the arm (retract, incise,
release) are the driver's own methods, called by the sequencer between these.

    observe -> plan_trajectory -> (retract) -> observe -> classify -> update_map -> predict
      -> propose_incision -> (incision gate, incise or the operator's cut, release) -> measure -> propose_next
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from bro_console.camera.frames import RGBDFrame, depth_to_cloud
from bro_console.camera.segmentation import segment_tissue
from bro_console.core.acquisition import acquisition_values_from_moments, select_acquisition_point_from_moments
from bro_console.core.exposure import (
    PAPER_CLEARANCE_M,
    ExposureFailure,
    ExposureMemory,
    allowed_points,
    judge_exposure,
    kind_for,
    plane_kind,
    repeat_failures,
)
from bro_console.core.incision import IncisionRule, candidates_with_rule
from bro_console.core.metrics import auprc
from bro_console.core.retraction import plan_retraction
from bro_console.core.sbhm import SBHM, PredictiveMoments, with_marginal_variances
from bro_console.loop.array_types import Colors, Floats, Mask
from bro_console.loop.gates import IncisionProposal, RetractionProposal
from bro_console.loop.settings import LoopSettings
from bro_console.perception.observations import Observations, observations
from bro_console.records import StepMetrics
from bro_console.robot.driver import GroundTruth, IncisionReport, OperatorCuts, RobotDriver
from bro_console.robot.ik import SerialKinematics
from bro_console.robot.trajectory import RetractionTrajectory, default_grasp_point, plan_retraction_trajectory


class LoopError(RuntimeError):
    """A step could not be completed (bad observation, classifier failure); nothing was committed."""


class Classifier(Protocol):
    """What the loop needs of the attachment classifier (see :mod:`bro_console.perception.ensemble`)."""

    def predict_proba(self, cloud: Floats, query_points: Floats) -> Floats: ...


@runtime_checkable
class NoisyClassifier(Protocol):
    """A classifier with logit noise (the noise study) whose draws are reseeded per step."""

    def reseed_noise(self, seed: int | list[int]) -> None: ...


@runtime_checkable
class ScoredIncision(Protocol):
    """An incision report that knows how accurate the cut was (the simulator's)."""

    accuracy: float
    accuracy_any_disc: float


@dataclass(frozen=True, eq=False)
class Observation:
    """One checked observation: the (segmented) cloud P_t, its colours and the frame it came from."""

    cloud: Floats
    colors: Colors | None
    frame: RGBDFrame


@dataclass(frozen=True, eq=False)
class Classification:
    """The ensemble's output on P_t: probabilities (N_e, N, 3) and the data set D built from them."""

    probabilities: Floats
    data: Observations


@dataclass(frozen=True, eq=False)
class MapUpdate:
    """The SBHM after the update (a new object; the input map is untouched) and its EM iterations."""

    sbhm: SBHM
    iterations: int


@dataclass(frozen=True, eq=False)
class Posterior:
    """The predictive distribution of f over the query grid.

    ``moments`` are the map's exact marginal moments (no sampling): every decision (incision candidates,
    q*, the acquisition values) uses them, so the same data gives the same decision. ``cov`` is Sigma_f for
    the record: the Monte-Carlo correlations with the exact marginal variances on the diagonal, (N, N), or
    the marginal variances alone, (N,), for a map updated by the local solver.
    """

    moments: PredictiveMoments
    cov: Floats

    @property
    def mu(self) -> Floats:
        """mu_f, the probit-approximated predictive mean (N,)."""
        return self.moments.mu


@dataclass(frozen=True, eq=False)
class IncisionOutcome:
    """What an incision did: the query points cut now (none when the driver reports the cut was not made),
    whether it was made, and its accuracy where the backend knows it."""

    cut_now: Mask
    accuracy: float | None = None
    accuracy_any_disc: float | None = None
    performed: bool = True


@dataclass(frozen=True, eq=False)
class NextProposal:
    """The proposal for the next step (None at the last step) and the acquisition values behind it."""

    retraction: RetractionProposal | None
    acquisition_values: Floats


def observe(driver: RobotDriver, segment: bool) -> Observation:
    """One frame from the driver, checked, as a cloud; the tissue only when ``segment`` (real cameras).

    Raises:
        LoopError: not an RGBDFrame, all-NaN depth, an empty cloud, or no tissue off the surface.
    """
    frame = driver.observe()
    if not isinstance(frame, RGBDFrame):
        raise LoopError(f"the driver returned {type(frame).__name__}, not an RGBDFrame")
    if np.isnan(frame.depth_m).all():
        raise LoopError("observation: the depth image is all NaN (camera fault)")
    cloud, colors = depth_to_cloud(frame)
    kept_colors: Colors | None = colors
    if cloud.shape[0] == 0:
        raise LoopError("observation: the point cloud is empty (no valid depth in range)")
    if segment:
        segmented = segment_tissue(cloud, colors)
        if segmented.points.shape[0] == 0:
            raise LoopError("observation: no tissue found off the surface plane")
        cloud, kept_colors = segmented.points, segmented.colors
    return Observation(cloud, kept_colors, frame)


def plan_trajectory(cloud: Floats, proposal: RetractionProposal,
                    kinematics: SerialKinematics) -> RetractionTrajectory | None:
    """Tool waypoints for the approved retraction, planned on the tissue as the camera sees it now.

    Returns None when the lifted side holds no observed tissue (q* is already in view: nothing to move).
    Raises ValueError when the arm cannot reach a waypoint (the step is aborted, not half-done).
    """
    try:
        grasp = default_grasp_point(cloud, proposal.plane)
    except ValueError:
        return None
    return plan_retraction_trajectory(grasp, proposal.plane, kinematics)


def classify(classifier: Classifier, cloud: Floats, query_points: Floats,
             noise_seed: list[int]) -> Classification:
    """Class probabilities at every query point and the data set D (SPEC section 3).

    A :class:`NoisyClassifier` is reseeded with ``noise_seed`` first, so its logit noise is drawn per
    step like every other random choice.

    Raises:
        LoopError: the classifier returned the wrong shape or non-finite values.
    """
    if isinstance(classifier, NoisyClassifier):
        classifier.reseed_noise(noise_seed)
    probs = np.asarray(classifier.predict_proba(cloud, query_points), dtype=np.float64)
    if probs.ndim != 3 or probs.shape[1:] != (query_points.shape[0], 3) or not np.all(np.isfinite(probs)):
        raise LoopError(f"classifier returned probabilities of shape {probs.shape} (or non-finite)")
    return Classification(probs, observations(probs, query_points))


def update_map(sbhm: SBHM, data: Observations, settings: LoopSettings) -> MapUpdate:
    """The SBHM after the variational EM update on D (SPEC section 2), computed on a copy of ``sbhm``."""
    updated = SBHM.from_dict(sbhm.to_dict())
    result = updated.update(data.points, data.labels, n_iter=settings.em_iterations, tol=settings.em_tol,
                            warm_start=settings.em_warm_start, accelerate=settings.em_accelerate,
                            solver=settings.sbhm_solver)
    return MapUpdate(updated, int(result.iterations))


def predict(sbhm: SBHM, query_points: Floats, settings: LoopSettings, rng: np.random.Generator) -> Posterior:
    """The exact predictive moments over the grid and Sigma_f for the record (``rng`` draws only Sigma_f's
    correlations). A map updated by the local or the spectral solver (``SBHM.compact``) records the marginal
    variances alone: an N x N covariance is what those solvers avoid on large grids (issue 25)."""
    moments = sbhm.predictive_moments(query_points)
    if sbhm.compact:
        return Posterior(moments, moments.variance.copy())
    _, cov = sbhm.predict(query_points, n_samples=settings.mc_samples, rng=rng)
    return Posterior(moments, with_marginal_variances(cov, moments.variance))


def propose_incision(query_points: Floats, posterior: Posterior, visible: Mask, cut: Mask,
                     rule: IncisionRule) -> IncisionProposal:
    """The incision candidates of the rule (SPEC section 4) not cut before, among the visible points."""
    candidates = candidates_with_rule(query_points, posterior.mu, visible, rule) & ~cut
    return IncisionProposal(np.flatnonzero(candidates).astype(np.int64), visible)


def incise(driver: RobotDriver, query_points: Floats, proposal: IncisionProposal) -> IncisionOutcome:
    """Have the driver cut at the proposal's points; the cut mask and, from a simulator, the accuracy."""
    return _outcome(driver.execute_incision(query_points[proposal.indices]), query_points, proposal)


def operator_incision(driver: OperatorCuts, query_points: Floats, proposal: IncisionProposal,
                      performed: bool, seconds: float) -> IncisionOutcome:
    """The incision the operator made by hand (``performed``) or not, as the driver reports it."""
    return _outcome(driver.operator_incision(query_points[proposal.indices], performed, seconds), query_points,
                    proposal)


def _outcome(report: IncisionReport, query_points: Floats, proposal: IncisionProposal) -> IncisionOutcome:
    cut_now = np.zeros(query_points.shape[0], dtype=bool)
    if not report.performed:  # the operator said "not cut", or a recording: nothing is marked cut
        return IncisionOutcome(cut_now, performed=False)
    cut_now[proposal.indices] = True
    if not isinstance(report, ScoredIncision):
        return IncisionOutcome(cut_now)
    return IncisionOutcome(cut_now, _finite_or_none(report.accuracy), _finite_or_none(report.accuracy_any_disc))


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def measure(truth: GroundTruth | None, after: GroundTruth | None, posterior: Posterior,
            incision: IncisionOutcome | None) -> StepMetrics:
    """AUPRC of mu_f against y_t before the incision, the discs left after it, the incision's accuracy."""
    return StepMetrics(
        auprc=None if truth is None else auprc(truth.attached, posterior.mu),
        discs_left=None if after is None else after.discs_left,
        incision_accuracy=None if incision is None else incision.accuracy,
        incision_accuracy_any_disc=None if incision is None else incision.accuracy_any_disc,
    )


def plan(query_points: Floats, p_attached: Floats, q_star: int, settings: LoopSettings,
         tissue_centre: Floats, rng: np.random.Generator,
         memory: ExposureMemory | None = None) -> RetractionProposal:
    """The retraction proposal exposing ``q_star``. Without ``memory`` (step 0, the paper's initial
    retraction): the planner's plane of the settings' family with the paper's clearance. With it: the
    kind and clearance of the settings' exposure policy (:mod:`bro_console.core.exposure`)."""
    policy = settings.exposure
    if memory is None:
        family, clearance = settings.plane_family, PAPER_CLEARANCE_M
    else:
        family = kind_for(query_points, q_star, memory, policy, tissue_centre)
        clearance = policy.clearance_m
    result = plan_retraction(query_points, p_attached, q_star, settings.plane_samples, rng, clearance_m=clearance,
                             family=family, centre=tissue_centre)
    return RetractionProposal(q_star, result.plane, result.lifted_mask, result.cost)


def judge(classification: Classification, retraction: RetractionProposal, step: int, tissue_centre: Floats,
          memory: ExposureMemory, settings: LoopSettings, query_points: Floats,
          previous_q_star: int | None) -> tuple[bool, ExposureMemory]:
    """Whether the executed retraction exposed its q* (the ensemble's occlusion mask on this step's
    observation, :func:`~bro_console.core.exposure.judge_exposure`) and the memory for step ``step + 1``
    (this failure added, and a repeat of ``previous_q_star``, the previous executed retraction's q*, as
    :func:`~bro_console.core.exposure.repeat_failures` counts it; old ones forgotten)."""
    exposed = judge_exposure(classification.data.mean_proba[:, 2], retraction.q_star_index)
    failure = None if exposed else ExposureFailure(retraction.q_star_index,
                                                   plane_kind(retraction.plane, tissue_centre), step)
    repeats = repeat_failures(query_points, retraction.q_star_index, previous_q_star, step, settings.exposure)
    return exposed, memory.after(failure, step + 1, settings.exposure.memory_steps, repeats)


def propose_next(acquisition: str, posterior: Posterior, query_points: Floats, settings: LoopSettings,
                 tissue_centre: Floats, acquire_rng: np.random.Generator,
                 plan_rng: np.random.Generator, memory: ExposureMemory = ExposureMemory()) -> NextProposal:
    """q*_{t+1} = argmax of the acquisition function over the points the exposure policy allows, and the
    plane that exposes it (paper Sec. BRO; the policy "none" allows every point, as the paper)."""
    allowed = allowed_points(query_points, memory, settings.exposure, tissue_centre)
    q_star = select_acquisition_point_from_moments(acquisition, posterior.moments, acquire_rng, eps=settings.eps,
                                                   allowed=allowed)
    values = acquisition_values_from_moments(acquisition, posterior.moments, settings.eps)
    return NextProposal(plan(query_points, posterior.mu, q_star, settings, tissue_centre, plan_rng, memory), values)
