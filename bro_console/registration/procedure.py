"""Measuring a registration with a :class:`~bro_console.robot.dvrk.DvrkDriver` and an RGB-D camera.

1. **Surface.** One frame's camera-frame cloud is segmented (:func:`~bro_console.camera.segmentation.segment_tissue`:
   RANSAC plane, least-squares refit, largest off-plane cluster): the plane is the resection surface, the
   cluster the tissue, whose footprint centre (:func:`~bro_console.core.registration.footprint_centre`) is
   the scene origin. The operator accepts the plane before the arm moves (``accept_surface``).
2. **Arm.** The arm is enabled and homed if it is not yet; from where the tool tip then is, the driver
   visits a grid of offsets
   (default 3 x 3 in x, y, +-2.5 cm, at two heights +-1.5 cm: 18 poses, snake order), keeping the start
   orientation. The offsets are in the driver's scene frame, which before registration is its nominal
   placement: every goal still passes the driver's workspace box and speed limit. At each pose one frame
   is read, the bead detected (:func:`~bro_console.camera.marker.detect_bead`) and ``measured_cp`` read
   (the arm is at rest, so frame and pose are simultaneous). The arm returns to its start pose.
3. **Solve** (:func:`~bro_console.registration.calibration.solve_registration`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from bro_console.camera.frames import RGBDFrame, depth_to_cloud
from bro_console.camera.marker import BeadConfig, BeadDetection, detect_bead
from bro_console.camera.segmentation import SegmentationConfig, segment_tissue
from bro_console.core.registration import footprint_centre
from bro_console.registration.calibration import RegistrationInputs
from bro_console.robot.dvrk import DvrkDriver


@dataclass(frozen=True)
class PoseGrid:
    """Tool-tip offsets from the start position, metres, driver's scene frame.

    Attributes:
        half_extent_xy_m: the grid spans +-this in x and y.
        xy_count: points per axis in x and y (>= 2).
        z_offsets_m: the heights.
    """

    half_extent_xy_m: float = 0.025
    xy_count: int = 3
    z_offsets_m: tuple[float, ...] = (-0.015, 0.015)

    def __post_init__(self) -> None:
        if self.xy_count < 2 or self.xy_count ** 2 * len(self.z_offsets_m) < 8 or not self.half_extent_xy_m > 0:
            raise ValueError(f"a pose grid needs >= 8 well-spread poses, got {self}")


@dataclass(frozen=True)
class ProcedureConfig:
    """How :func:`measure_registration` measures.

    Attributes:
        grid: the tool-tip poses.
        bead: the marker and its detector.
        segmentation: the surface plane fit.
        marker_offset_m: (3,) the bead's centre in the tool-tip frame, metres.
        settle_s: wait after each move before the frame is read (a real arm rings down, a camera has latency).
    """

    grid: PoseGrid = PoseGrid()
    bead: BeadConfig = BeadConfig()
    segmentation: SegmentationConfig = SegmentationConfig()
    marker_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    settle_s: float = 0.2


@dataclass(frozen=True, eq=False)
class SurfaceFit:
    """The surface plane and the tissue as one frame shows them (camera frame, metres).

    Attributes:
        plane: (4,) (a, b, c, d), unit normal, d >= 0 (the camera on the +normal side).
        tissue_centre: (3,) the tissue footprint's centre on the plane.
        n_plane_points, n_tissue_points: points of the frame on the plane and in the tissue.
        camera_height_m: the camera's distance from the plane (= d).
        tilt_deg: angle between the camera's optical axis and the plane's normal.
    """

    plane: np.ndarray
    tissue_centre: np.ndarray
    n_plane_points: int
    n_tissue_points: int
    camera_height_m: float
    tilt_deg: float


def camera_cloud(frame: RGBDFrame) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 3) metres camera frame, colours (n, 3) uint8) of ``frame``, whatever its camera_to_scene."""
    return depth_to_cloud(replace(frame, camera_to_scene=np.eye(4)))


def fit_surface(frame: RGBDFrame, config: SegmentationConfig = SegmentationConfig()) -> SurfaceFit:
    """The resection surface and the tissue's centre in ``frame`` (module docstring, step 1).

    Raises:
        ValueError: no depth, or no tissue off the plane.
    """
    points, colors = camera_cloud(frame)
    if len(points) < 3:
        raise ValueError("the camera's frame holds no valid depth")
    segmentation = segment_tissue(points, colors, config)
    if len(segmentation.points) == 0:
        raise ValueError("no tissue found off the surface plane: is the tissue in view?")
    plane = segmentation.plane
    tilt = float(np.degrees(np.arccos(np.clip(-plane[2], -1.0, 1.0))))
    return SurfaceFit(plane, footprint_centre(segmentation.points, plane), segmentation.n_plane_inliers,
                      len(segmentation.points), float(plane[3]), tilt)


def registration_poses(start: np.ndarray, grid: PoseGrid = PoseGrid()) -> np.ndarray:
    """(n, 4, 4) tool-tip goals, scene frame: ``start`` ((4, 4)) moved by the grid's offsets, snake order."""
    axis = np.linspace(-grid.half_extent_xy_m, grid.half_extent_xy_m, grid.xy_count)
    goals = []
    rows = 0  # rows visited so far: every other row runs backwards in x, every other layer in y
    for layer, dz in enumerate(grid.z_offsets_m):
        for dy in axis if layer % 2 == 0 else axis[::-1]:
            for dx in axis if rows % 2 == 0 else axis[::-1]:
                goal = start.copy()
                goal[:3, 3] += (dx, dy, dz)
                goals.append(goal)
            rows += 1
    return np.array(goals)


@dataclass(frozen=True, eq=False)
class Measurement:
    """What :func:`measure_registration` measured: the inputs to solve, and what each pose saw."""

    inputs: RegistrationInputs
    surface: SurfaceFit
    detections: tuple[BeadDetection | None, ...]


def measure_registration(driver: DvrkDriver, read_frame: Callable[[], RGBDFrame],
                         config: ProcedureConfig = ProcedureConfig(), *,
                         accept_surface: Callable[[SurfaceFit], bool] = lambda _: True,
                         on_pose: Callable[[int, int, BeadDetection | None], None] | None = None) -> Measurement:
    """Fit the surface, then move the arm through the pose grid detecting the bead (module docstring).

    Args:
        driver: the arm (its workspace box and speed limit apply to every goal).
        read_frame: the camera.
        config: poses, marker, plane fit.
        accept_surface: asked with the surface fit before the arm moves; False stops (ValueError).
        on_pose: called after each pose with (index, count, detection or None), for progress.

    Raises:
        ValueError: no surface or tissue in view, or the surface was not accepted.
        DriverFault: the arm faulted or refused a goal (WorkspaceError).
    """
    driver.make_ready()
    surface = fit_surface(read_frame(), config.segmentation)
    if not accept_surface(surface):
        raise ValueError("the surface plane was not accepted; nothing moved")
    start = driver.tool_pose()
    goals = registration_poses(start, config.grid)
    poses, found, detections = [], [], []
    for i, goal in enumerate(goals):
        driver.move_tool_to(goal)
        time.sleep(config.settle_s)
        frame = read_frame()
        poses.append(driver.measured_cp())
        detection = detect_bead(frame, config.bead)
        found.append(detection)
        detections.append(np.full(3, np.nan) if detection is None else detection.centre)
        if on_pose is not None:
            on_pose(i, len(goals), detection)
    driver.move_tool_to(start)
    inputs = RegistrationInputs(surface.plane, surface.tissue_centre, np.array(poses), np.array(detections),
                                np.array(config.marker_offset_m, dtype=np.float64))
    return Measurement(inputs, surface, tuple(found))
