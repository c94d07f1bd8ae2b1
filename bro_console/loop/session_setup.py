"""A loop's session in the store: the row a new run creates, and what a stored run resumes from.

The session row records the loop's settings and the tissue centre its planes pass through, so that
:func:`stored_session` gives a resumed loop exactly the inputs the first one had; the acquisition function
is the one the last step used (an operator may have changed it mid-run).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from bro_console.core.retraction import RetractionPlane
from bro_console.loop.array_types import Floats
from bro_console.loop.gates import RetractionProposal
from bro_console.loop.settings import LoopSettings
from bro_console.records import SessionInfo, StepRecord, StepStore


def create_session(store: StepStore, info: SessionInfo | None, settings: LoopSettings,
                   query_points: Floats, tissue_centre: Floats) -> int:
    """Insert the session row of a new run (``info`` with the loop's settings, seed, grid and plane centre)."""
    info = info or SessionInfo(scene="unknown", settings={}, seed=settings.seed, robot_backend="unknown")
    info = replace(info, settings={**info.settings, "loop": settings.to_json(),
                                   "tissue_centre": [float(v) for v in tissue_centre]},
                   seed=settings.seed, query_points=query_points)
    return store.create_session(info)


@dataclass(frozen=True, eq=False)
class StoredRun:
    """What a stored session resumes from.

    Attributes:
        settings: the run's settings (acquisition: the last step's).
        query_points: (N, 3) float64, metres, scene frame, z = 0.
        tissue_centre: (2,) the planes' centre, or None (sessions that did not record it).
        last: the last committed step (None: none was committed).
    """

    settings: LoopSettings
    query_points: Floats
    tissue_centre: Floats | None
    last: StepRecord | None


def stored_run(store: StepStore, session_id: int) -> StoredRun:
    """The settings, grid, plane centre and last step of stored session ``session_id``.

    Raises:
        ValueError: the session has no query points, or its last step no cut mask (it cannot be resumed).
    """
    stored = store.session(session_id)
    settings = LoopSettings.from_json(stored.info.settings["loop"])
    if stored.info.query_points is None:
        raise ValueError(f"session {session_id} has no query points; it cannot be resumed")
    centre = stored.info.settings.get("tissue_centre")
    query_points = np.asarray(stored.info.query_points, dtype=np.float64)
    if query_points.shape[1] == 2:
        query_points = np.column_stack([query_points, np.zeros(len(query_points))])
    last = store.last_step(session_id)
    if last is not None and last.acquisition:
        settings = replace(settings, acquisition=last.acquisition)
    if last is not None and last.cut is None:
        raise ValueError(f"session {session_id} step {last.index} has no cut mask; it cannot be resumed")
    return StoredRun(settings, query_points, None if centre is None else np.asarray(centre, np.float64), last)


def proposal_from_record(record: StepRecord, query_points: Floats) -> RetractionProposal:
    """The next step's retraction proposal as ``record`` stored it (lifted points and cost recomputed)."""
    assert record.proposal.plane is not None and record.proposal.acquisition_index is not None
    plane = RetractionPlane.from_coefficients(*record.proposal.plane)
    lifted = plane.lifted(query_points)
    return RetractionProposal(record.proposal.acquisition_index, plane, lifted, float(record.mu_f[lifted].sum()))
