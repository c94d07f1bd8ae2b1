"""The loop on a real dVRK: DvrkDriver on the CRTK topics, a real camera, a query grid from what it sees.

The query grid Q (SPEC section 1) is laid over the tissue's footprint as the first observation shows
it: the cloud is segmented (surface plane removed, largest cluster kept), and Q is a regular grid at
``spacing_m`` on z = 0 over the footprint's bounding box plus ``margin_m``. Every later cloud is
segmented the same way (``LoopSettings.segment_tissue``). Incisions are the operator's, confirmed at the
loop's cut gate.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bro_console.camera.frames import RGBDFrame, depth_to_cloud
from bro_console.camera.segmentation import segment_tissue
from bro_console.camera.observed_world import ObservedWorld
from bro_console.loop.array_types import Floats
from bro_console.loop.composition import LoopParts, build_loop
from bro_console.loop.engine import DissectionLoop
from bro_console.loop.settings import LoopSettings
from bro_console.loop.stages import Classifier
from bro_console.records import SessionInfo, StepStore
from bro_console.robot.transport import TransportFactory, ros1_transport


def query_grid_over(points: Floats, spacing_m: float = 0.005, margin_m: float = 0.01) -> Floats:
    """A regular grid on z = 0 covering the (x, y) bounding box of ``points`` plus a margin.

    Args:
        points: (n, 3) tissue points, metres, scene frame.

    Returns:
        (N, 3) float64 query points, metres, scene frame, z = 0.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or not np.all(np.isfinite(points)):
        raise ValueError(f"points must be a finite (n, 3) array with n >= 1, got shape {points.shape}")
    if not (spacing_m > 0 and margin_m >= 0):
        raise ValueError(f"need spacing_m > 0 and margin_m >= 0, got {spacing_m}, {margin_m}")
    lower, upper = points[:, :2].min(axis=0) - margin_m, points[:, :2].max(axis=0) + margin_m
    axes = [np.arange(lo, hi + 0.5 * spacing_m, spacing_m) for lo, hi in zip(lower, upper)]
    x, y = np.meshgrid(*axes, indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])


def first_view(frame: RGBDFrame, spacing_m: float = 0.005, margin_m: float = 0.01) -> tuple[Floats, Floats]:
    """The tissue in the first frame (segmented) and the query grid over it (:func:`query_grid_over`).

    Returns:
        tissue: (n, 3) float64 tissue points, metres, scene frame.
        query_points: (N, 3) float64, metres, scene frame, z = 0.

    Raises:
        ValueError: the frame holds no valid depth, or no tissue off the surface plane.
    """
    cloud, colors = depth_to_cloud(frame)
    if len(cloud) < 3:
        raise ValueError("the camera's first frame holds no valid depth")
    tissue = segment_tissue(cloud, colors).points
    if len(tissue) == 0:
        raise ValueError("no tissue found off the surface plane in the camera's first frame")
    return tissue, query_grid_over(tissue, spacing_m, margin_m)


@dataclass
class RealDvrkSession:
    """A loop on a dVRK with its observed world (for the console)."""

    loop: DissectionLoop
    world: ObservedWorld


def dvrk_loop(read_frame: Callable[[], RGBDFrame], settings: LoopSettings, store: StepStore | None = None,
              classifier: Classifier | None = None, arm: str = "PSM1", spacing_m: float = 0.005,
              margin_m: float = 0.01, weights: str | Path | None = None, *,
              scene_from_arm: Floats, transport: TransportFactory = ros1_transport) -> RealDvrkSession:
    """A loop on the dVRK arm ``arm`` and the camera ``read_frame``; ``transport`` makes the arm's CRTK
    transport (default: ROS 1, ROS_MASTER_URI from the environment).

    ``scene_from_arm`` ((4, 4), the measured placement of the arm's base in the scene frame, from a
    calibration file) is required: a real arm is never commanded in an assumed frame. The driver and the
    trajectory planner use it.

    Raises:
        ValueError: the first frame shows no tissue.
    """
    from bro_console.robot.dh_kinematics import DhKinematics
    from bro_console.robot.dvrk import DvrkDriver

    frame = read_frame()
    tissue, query_points = first_view(frame, spacing_m, margin_m)
    driver = DvrkDriver(transport(arm), observe_frame=read_frame, scene_from_arm=scene_from_arm)
    settings = replace(settings, segment_tissue=True)
    info = SessionInfo(scene="dvrk", settings={"arm": arm}, seed=settings.seed, robot_backend="dvrk")
    # The paper's planes pass through the tissue's centre: on a real camera, the observed tissue's centroid.
    parts = LoopParts(driver, query_points, info, tissue[:, :2].mean(axis=0),
                      DhKinematics(scene_from_base=scene_from_arm))
    loop = build_loop(parts, settings, store=store, classifier=classifier, weights=weights)
    return RealDvrkSession(loop, ObservedWorld(frame, query_points, tissue))
