"""The loop offline on a recording (``run --recorded``): one recorded frame per step, nothing moves.

The query grid and the plane centre come from the first frame, as on a real dVRK
(:func:`bro_console.loop.real_dvrk.first_view`); every cloud is segmented. Step t observes frame t
(:class:`~bro_console.robot.recorded_driver.RecordedDriver`), so a run has at most as many steps as the
recording has frames. The session row names the recording (``settings["recording"]``): where it came
from, the frames' stamps, the camera calibration and, if the bag has them, the PSM readings at each frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from bro_console.camera.frames import RGBDFrame
from bro_console.loop.array_types import Floats
from bro_console.loop.composition import LoopParts, build_loop
from bro_console.loop.engine import DissectionLoop
from bro_console.loop.json_types import JsonObject
from bro_console.loop.real_dvrk import first_view
from bro_console.loop.settings import LoopSettings
from bro_console.loop.stages import Classifier
from bro_console.records import SessionInfo, StepStore
from bro_console.robot.bag_psm import PsmReading
from bro_console.robot.recorded_driver import RecordedDriver


@dataclass(frozen=True, eq=False)
class RecordedView:
    """The frames a run will use and what the loop lays over the first one.

    Attributes:
        frames: the recording's first frames, one per step, in time order.
        tissue: (n, 3) float64 tissue points of the first frame, metres, scene frame.
        query_points: (N, 3) float64 query grid over the tissue, metres, scene frame, z = 0.
        psm: one PSM reading per frame (:func:`~bro_console.robot.bag_psm.read_psm`), or None.
    """

    frames: list[RGBDFrame]
    tissue: Floats
    query_points: Floats
    psm: list[PsmReading] | None = None


def recorded_view(frames: Sequence[RGBDFrame], max_steps: int, *, spacing_m: float = 0.005, margin_m: float = 0.01) -> RecordedView:
    """The first ``max_steps`` of ``frames`` (read now, so a bad one fails before anything is written), the
    tissue and the query grid (:func:`~bro_console.loop.real_dvrk.first_view` of the first frame).

    Raises:
        ValueError: no frames, a frame that cannot be read, or no tissue in the first frame.
    """
    used = [frames[i] for i in range(min(max_steps, len(frames)))]
    if not used:
        raise ValueError("the recording holds no frames")
    tissue, query_points = first_view(used[0], spacing_m, margin_m)
    return RecordedView(used, tissue, query_points)


def recorded_loop(view: RecordedView, settings: LoopSettings, *, source: JsonObject,
                  store: StepStore | None = None, classifier: Classifier | None = None,
                  weights: str | Path | None = None) -> DissectionLoop:
    """A loop on the frames of ``view``; its step limit is the number of frames.

    Args:
        view: the frames, PSM readings and query grid (:func:`recorded_view`).
        settings: loop settings (``segment_tissue`` is turned on, ``max_steps`` set to the frames).
        source: what the session row records of the recording (path, kind, topics).
        store: optional session store to record into.
        classifier: the classifier (default: :func:`~bro_console.loop.composition.load_classifier` of ``weights``).
        weights: the ensemble file (None: the shipped one); its path and sha256 go into the session row.
    """
    settings = replace(settings, segment_tissue=True, max_steps=len(view.frames))
    recording = {**source, "frames": len(view.frames), "stamps_s": [frame.timestamp_s for frame in view.frames],
                 "camera_to_scene": view.frames[0].camera_to_scene.tolist(),
                 "psm": None if view.psm is None else [reading.to_json() for reading in view.psm]}
    info = SessionInfo(scene="recording", settings={"recording": recording}, seed=settings.seed,
                       robot_backend="recording")
    parts = LoopParts(RecordedDriver(view.frames, view.psm), view.query_points, info, view.tissue[:, :2].mean(axis=0))
    return build_loop(parts, settings, store=store, classifier=classifier, weights=weights)
