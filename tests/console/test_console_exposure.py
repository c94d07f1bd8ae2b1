"""The console says so when the last retraction did not expose q* (issue 21): the words on the status line
and with the proposal, and the camera image marks where q* was."""

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from bro_console.camera.frames import CameraIntrinsics, RGBDFrame
from bro_console.console.camera_image import PlanOverlay, camera_panel_images, project
from bro_console.console.exposure_note import exposure_note
from bro_console.console.palette import MISSED_ORANGE
from bro_console.core.exposure import ExposurePolicy
from bro_console.records import ExecutedRetraction

sys.path.insert(0, str(Path(__file__).parents[1] / "store"))
from store_factory import grid, make_record  # noqa: E402

POINTS = np.column_stack([grid(5), np.zeros(25)])  # 5 mm grid from (0, 0) to (20, 20) mm
CENTRE = np.array([0.01, 0.01])


def failed_record(q_star: int = 3, plane=(1.0, 0.0, 0.01)):
    record = make_record(1)
    return replace(record, executed=ExecutedRetraction(q_star, np.array(plane), True), q_star_exposed=False)


def test_no_note_when_the_retraction_exposed_q_star_or_none_was_judged():
    record = failed_record()
    for exposed in (True, None):
        assert exposure_note(replace(record, q_star_exposed=exposed), POINTS, 7, (1.0, 0.0, 0.01), CENTRE,
                             ExposurePolicy()) == ""
    assert exposure_note(None, POINTS, 7, (1.0, 0.0, 0.01), CENTRE, ExposurePolicy()) == ""


def test_the_note_names_the_missed_point_in_mm_and_what_the_proposal_does():
    record = failed_record(q_star=3)  # grid point (0, 15) mm, missed with a centre half-plane (c = n . centre)
    x, y = POINTS[3, :2] * 1000
    head = f"the last retraction did not expose q* at ({x:.1f}, {y:.1f}) mm; this proposal "
    retry = exposure_note(record, POINTS, 3, (0.0, 1.0, 0.0), CENTRE, ExposurePolicy("margin"))
    assert retry.startswith(head) and "tries it again with a free-offset plane" in retry and "20 mm" in retry
    moved = exposure_note(record, POINTS, 24, (1.0, 0.0, 0.01), CENTRE, ExposurePolicy("tabu"))
    assert moved.startswith(head + "targets another point, q* at (20.0, 20.0) mm") and "set aside" in moved
    same = exposure_note(record, POINTS, 3, (0.0, 1.0, 0.01), CENTRE, ExposurePolicy("none"))
    assert same.startswith(head) and "same kind of retraction" in same


def test_the_camera_image_marks_the_missed_q_star_with_an_orange_cross():
    k = CameraIntrinsics(320, 240, 300.0, 300.0, 160.0, 120.0)
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, -0.3]  # the camera 30 cm in front of the plane z = 0, looking along +z
    frame = RGBDFrame(np.full((240, 320), 0.3, np.float32), np.zeros((240, 320, 3), np.uint8), k, pose)
    missed = np.array([0.01, 0.02, 0.0])
    rgb, _ = camera_panel_images(frame, plan=PlanOverlay(missed_q_star=missed), min_width=320)
    orange = np.all(rgb == MISSED_ORANGE, axis=-1)
    v, u = np.nonzero(orange)
    uv, inside = project(frame, missed[None])
    assert inside[0] and orange.sum() > 20
    assert abs(np.median(u) - uv[0, 0]) <= 1.5 and abs(np.median(v) - uv[0, 1]) <= 1.5
    plain, _ = camera_panel_images(frame, min_width=320)
    assert not np.all(plain == MISSED_ORANGE, axis=-1).any()
