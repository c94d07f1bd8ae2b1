"""Synthetic but well-formed session/step records for the store tests (imported by tests and subprocesses)."""

from __future__ import annotations

import numpy as np

from bro_console.records import (
    ExecutedRetraction,
    LabelCounts,
    OperatorDecision,
    Proposal,
    RetractionChoice,
    SessionInfo,
    StepMetrics,
    StepRecord,
    rng_state,
)


def grid(n_side: int) -> np.ndarray:
    """(n_side**2, 2) query grid at 5 mm spacing, metres."""
    axis = np.arange(n_side) * 0.005
    return np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)


def make_info(n_side: int = 5, seed: int = 7) -> SessionInfo:
    return SessionInfo(scene="box", settings={"acq": "ei", "eps": 1.0, "gamma": 1e4, "em_iterations": 20},
                       seed=seed, robot_backend="sim", query_points=grid(n_side))


def make_record(index: int, n_side: int = 5, n_members: int = 4, seed: int = 0) -> StepRecord:
    """A step with random arrays of the right shapes; every array has full-precision random bits."""
    rng = np.random.default_rng([seed, index])
    n_query = n_side * n_side
    logits = rng.normal(size=(n_members, n_query, 3))
    probabilities = np.exp(logits) / np.exp(logits).sum(axis=2, keepdims=True)
    a = rng.normal(size=(n_query + 1, n_query + 1))
    precision = a @ a.T + np.eye(n_query + 1)
    precision = (precision + precision.T) / 2
    samples = rng.normal(size=(50, n_query))
    points = grid(n_side)
    labels = rng.integers(0, 2, size=n_query)
    return StepRecord(
        index=index,
        cloud=rng.normal(size=(200, 3)),
        cloud_colors=rng.integers(0, 256, size=(200, 3), dtype=np.uint8),
        probabilities=probabilities,
        observations=LabelCounts.from_labels(points, labels),
        sbhm_state={"hinge_points": points, "gamma": 1e4, "prior_variance": 1e4,
                    "mean": rng.normal(size=n_query + 1), "precision": precision, "n_updates": index + 1},
        mu_f=rng.uniform(size=n_query),
        sigma_f=np.cov(samples, rowvar=False) + rng.normal(scale=1e-12, size=(n_query, n_query)),
        proposal=Proposal(int(rng.integers(n_query)), np.array([0.6, 0.8, rng.normal()]),
                          np.array([1, 3, 4], np.int64)),
        rng_state=rng_state(rng),
        decisions=(OperatorDecision("incision", "approve", "autonomous"),
                   OperatorDecision("retraction", "override", "client-3 (surgeon)", {"q_star": 4})),
        timings_s={"classify": 0.1 + index, "update": 0.25, "predict": 1 / 3},
        driver_state={"jaw_deg": -20.0, "fault": None, "pose": [0.1, 0.2, 0.3]},
        metrics=StepMetrics(auprc=0.5 + 0.01 * index, discs_left=3, incision_accuracy=None),
        planned=RetractionChoice(int(rng.integers(n_query)), np.array([0.8, -0.6, rng.normal()])),
        executed=ExecutedRetraction(int(rng.integers(n_query)), np.array([0.6, 0.8, rng.normal()]), bool(index % 2)),
        executed_incision=np.array([1, 3], np.int64),
        visible=rng.uniform(size=n_query) > 0.3,
        cut=rng.uniform(size=n_query) > 0.9,
        acquisition="nei",
        acquisition_values=rng.uniform(size=n_query),
        em_iterations=20,
        truth=rng.integers(0, 2, size=n_query),
        truth_visible=rng.uniform(size=n_query) > 0.2,
    )


DETAIL_ARRAYS = ("visible", "cut", "acquisition_values", "truth", "truth_visible")
