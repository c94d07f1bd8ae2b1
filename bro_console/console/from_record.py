"""A stored step (:class:`~bro_console.records.StepRecord`) as a :class:`ConsoleView`.

The record holds the map and the decision; the scene around it (tissue surface, arm, camera, cut discs) comes
from the simulator or the robot and is passed in. Used for live steps and for step-through of a stored
session alike, so both show the same thing.
"""

from __future__ import annotations

import weakref

import numpy as np

from bro_console.camera.frames import CameraPose
from bro_console.console import view_state as vs
from bro_console.core.acquisition import acquisition_values_from_moments
from bro_console.core.retraction import RetractionPlane
from bro_console.core.sbhm import SBHM, PredictiveMoments
from bro_console.loop.array_types import Floats, Indices, Labels, Mask
from bro_console.records import Gate, StepRecord


def record_layers(record: StepRecord, *, acquisition: str = "ei",
                  ground_truth: Labels | Mask | None = None) -> dict[str, Floats]:
    """The heat-map layers of one step (N,) each.

    - posterior mean: mu_f; posterior std: the exact marginal std of f (:func:`record_moments`);
    - acquisition: the named function's value on the grid from the same exact moments (SPEC section 5;
      zeros for "random");
    - classifier votes: fraction of ensemble members whose argmax class is "attached" (SPEC section 3);
    - occlusion: 1 where the ensemble's mean p(occluded) > 0.5 (the points dropped from D), else 0;
    - ground truth (simulation only): ``ground_truth`` (N,) bool/0-1, y_t.

    Args:
        record: the step.  acquisition: one of ``ACQUISITION_FUNCTIONS``.
        ground_truth: (N,) attachment labels y_t, or None (real robot).
    """
    mu = record.mu_f
    moments = record_moments(record)
    votes = np.argmax(record.probabilities, axis=2)
    layers = {
        vs.POSTERIOR_MEAN: mu,
        vs.POSTERIOR_STD: moments.std,
        vs.ACQUISITION: acquisition_values_from_moments(acquisition, moments),
        vs.CLASSIFIER_VOTES: np.mean(votes == 1, axis=0),
        vs.OCCLUSION: (record.probabilities[:, :, 2].mean(axis=0) > 0.5).astype(np.float64),
    }
    if ground_truth is not None:
        truth = np.asarray(ground_truth)
        if truth.shape != mu.shape:
            raise ValueError(f"ground_truth must have shape {mu.shape}, got {truth.shape}")
        layers[vs.GROUND_TRUTH] = truth.astype(np.float64)
    return layers


_MOMENTS: weakref.WeakKeyDictionary[StepRecord, PredictiveMoments] = weakref.WeakKeyDictionary()


def record_moments(record: StepRecord) -> PredictiveMoments:
    """The step's exact predictive moments, recomputed from its map (the ones the loop decided on).

    Computed once per record (records are immutable; the console composes the live view from the last record
    at every refresh, and on a 2.5 mm grid the moments take a few tenths of a second). A record whose map
    state lacks the hinge points (a hand-built one) falls back to (mu_f, Sigma_f).
    """
    known = _MOMENTS.get(record)
    if known is None:
        known = _MOMENTS[record] = _moments_of(record)
    return known


def _moments_of(record: StepRecord) -> PredictiveMoments:
    state = record.sbhm_state
    if "hinge_points" in state and "gamma" in state and "prior_variance" in state:
        sbhm = SBHM.from_dict(state)
        if sbhm.hinge_points.shape[0] == record.mu_f.shape[0]:
            return sbhm.predictive_moments(sbhm.hinge_points)
    return PredictiveMoments.from_covariance(record.mu_f, record.sigma_f)


def view_from_record(record: StepRecord, *, query_points: Floats, tissue_vertices: Floats,
                     tissue_faces: Indices, acquisition: str = "ei", ground_truth: Labels | Mask | None = None,
                     pending_gate: Gate | None = None, mode: str | None = None,
                     latest_step: int | None = None,
                     cut_disc_centres: Floats | None = None, cut_disc_radii: Floats | None = None,
                     arm_links: tuple[vs.ArmLinkMesh, ...] = (), camera: CameraPose | None = None,
                     status: str = "") -> vs.ConsoleView:
    """Everything the console shows for ``record``.

    Args:
        record: the step (map, cloud, the retraction it executed, its incision candidates).
        query_points: (N, 2) or (N, 3) metres, scene frame (z = 0 when 2-D): the session's query grid.
        tissue_vertices: (V, 3) metres, scene frame.  tissue_faces: (F, 3) int.
        acquisition, ground_truth: see :func:`record_layers` (``acquisition`` is also shown as the loop's
            acquisition function).
        pending_gate: the gate waiting for the operator, or None (a stored step: nothing to approve).
        mode: the loop's mode ("supervised" / "autonomous"), or None.
        latest_step: the session's newest step (the step slider's range).
        cut_disc_centres: (D, 3) metres; cut_disc_radii: (D,) metres; None: no cut discs.
        arm_links, camera, status: passed through to the view.
    """
    q = np.asarray(query_points, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] not in (2, 3) or len(q) != len(record.mu_f):
        raise ValueError(f"query_points must have shape ({len(record.mu_f)}, 2 or 3), got {q.shape}")
    if q.shape[1] == 2:
        q = np.column_stack([q, np.zeros(len(q))])
    # A stored step shows the retraction it executed (older records: the proposal they hold).
    shown_plane = record.executed.plane if record.executed is not None else record.proposal.plane
    q_star = record.executed.q_star_index if record.executed is not None else record.proposal.acquisition_index
    plane = lifted = None
    if shown_plane is not None:
        retraction = RetractionPlane.from_coefficients(*shown_plane)
        plane = retraction.as_tuple()
        lifted = retraction.lifted(q)
    centres = np.zeros((0, 3)) if cut_disc_centres is None else np.asarray(cut_disc_centres, dtype=np.float64)
    radii = np.zeros(0) if cut_disc_radii is None else np.asarray(cut_disc_radii, dtype=np.float64)
    return vs.ConsoleView(
        step=record.index, tissue_vertices=np.asarray(tissue_vertices), tissue_faces=np.asarray(tissue_faces),
        query_points=q, layers=record_layers(record, acquisition=acquisition, ground_truth=ground_truth),
        cloud_points=record.cloud if len(record.cloud) else None,
        cloud_colors=record.cloud_colors if len(record.cloud) else None,
        acquisition_index=q_star, retraction_plane=plane, lifted_mask=lifted,
        incision_candidates=record.proposal.incision_indices, cut_disc_centres=centres, cut_disc_radii=radii,
        arm_links=arm_links, camera=camera, latest_step=latest_step, metrics_step=record.index,
        auprc=record.metrics.auprc,
        discs_left=record.metrics.discs_left, mode=mode, acquisition_function=acquisition,
        pending_gate=pending_gate, status=status,
        missed_q_star=record.executed.q_star_index if record.q_star_exposed is False and record.executed else None)
