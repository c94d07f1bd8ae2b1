"""What the console says when the last retraction did not expose its q* (issue 21), in words and mm."""

from __future__ import annotations

import numpy as np

from bro_console.core.exposure import ExposurePolicy, plane_kind
from bro_console.core.retraction import RetractionPlane
from bro_console.loop.array_types import Floats
from bro_console.records import StepRecord

KIND_WORDS = {"centre": "a half-plane through the tissue centre", "free": "a free-offset plane"}


def _mm(point: Floats) -> str:
    return f"({point[0] * 1000:.1f}, {point[1] * 1000:.1f}) mm"


def exposure_note(record: StepRecord | None, query_points: Floats, next_q_star: int | None,
                  next_plane: tuple[float, float, float] | None, tissue_centre: Floats,
                  policy: ExposurePolicy) -> str:
    """"the last retraction did not expose q* at (x, y) mm; this proposal ..." when ``record``'s retraction
    failed to expose its q* (``record.q_star_exposed`` False), else "".

    Args:
        record: the last committed step, or None.
        query_points: (N, 2|3) metres, scene frame.
        next_q_star, next_plane: the proposal now shown (None: nothing proposed).
        tissue_centre: (2,) metres, the point centre half-planes pass through.
        policy: the loop's exposure policy (what it does with the failure).
    """
    if record is None or record.q_star_exposed is not False or record.executed is None:
        return ""
    q = np.asarray(query_points, dtype=np.float64)
    missed = record.executed.q_star_index
    head = f"the last retraction did not expose q* at {_mm(q[missed])}"
    if next_q_star is None or next_plane is None:
        return f"{head}; nothing is proposed now"
    failed_kind = plane_kind(RetractionPlane.from_coefficients(*record.executed.plane), tissue_centre)
    kind = plane_kind(RetractionPlane.from_coefficients(*next_plane), tissue_centre)
    if np.hypot(*(q[next_q_star, :2] - q[missed, :2])) > policy.radius_m:
        aside = ("" if policy.name == "none" else
                 f" (points within {policy.radius_m * 1000:.0f} mm of the missed q* are set aside for "
                 f"{policy.memory_steps} steps for a retraction of that kind)")
        return f"{head}; this proposal targets another point, q* at {_mm(q[next_q_star])}{aside}"
    if kind != failed_kind:
        return (f"{head}; this proposal tries it again with {KIND_WORDS[kind]}, which lifts it "
                f"{policy.clearance_m * 1000:.0f} mm inside the lifted side")
    return (f"{head}; this proposal tries it again with the same kind of retraction ({KIND_WORDS[kind]}: "
            "the loop runs without exposure feedback)")
