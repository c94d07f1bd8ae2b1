"""What the console shows, without a browser (issue 22): the surgeon's words, the plan drawn in the camera's own
projection (checked against an independent pinhole formula), the camera-view preset's pose, where q* lies
against what lifts, the keyboard-shortcut script and the end-of-run summary."""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from bro_console.camera.frames import CameraIntrinsics, CameraPose, RGBDFrame, look_at
from bro_console.console import geometry, shortcuts
from bro_console.console import view_state as vs
from bro_console.console.camera_image import PlanOverlay, camera_panel_images, plan_overlay
from bro_console.console.demo_view import demo_view
from bro_console.console.export import launcher, step_caption
from bro_console.console.layers import LAYER_STYLES, layer_style
from bro_console.console.live_feeds import RUNNING_STATES, camera_caption
from bro_console.console.palette import CANDIDATE_MAGENTA, GOLD, GRASP_GREEN, LEGEND, LIFT_BLUE
from bro_console.console.panels import proposal_text
from bro_console.console.run_summary import run_summary, summary_file, summary_markdown
from bro_console.console.web_guard import page_policy
from bro_console.console.wording import (counted, decision_sentence, placement_note, state_words,
                                         target_placement)
from bro_console.loop.engine import STATES
from bro_console.records import OperatorDecision, StepMetrics

sys.path.insert(0, str(Path(__file__).parents[1] / "store"))
from store_factory import make_record  # noqa: E402

DEVELOPER_WORDS = ("query point", "SPEC", "probit", "SBHM", "Sigma", "planning-path", "posterior", "console:op-",
                   "ensemble", "(EM)")
"""Words of the method or the code that a surgeon does not read (the README's glossary maps them)."""


def _developer_words(text: str) -> list[str]:
    return [word for word in DEVELOPER_WORDS if word.lower() in text.lower()]


# ------------------------------------------------------------------ words
def test_counts_have_their_plural_and_states_read_as_words() -> None:
    assert [counted(n, "step") for n in (0, 1, 3)] == ["0 steps", "1 step", "3 steps"]
    assert counted(1, "disc") == "1 disc" and counted(2, "discus", "disci") == "2 disci"
    for state in STATES:  # every state the loop can be in, the status line says in words
        assert "-" not in state_words(state) and state_words(state) != "", state
    assert state_words("planning-path") == "planning the arm's path"
    assert set(RUNNING_STATES.values()) <= {state_words(s) for s in STATES}
    assert not any(_developer_words(text) for text in RUNNING_STATES.values())


def test_decisions_name_who_decided_without_session_ids() -> None:
    assert decision_sentence("retraction", "approve", "console:op-1a2b3c4d/tab7") == \
        "retraction approved by the operator"
    assert decision_sentence("incision", "skip", "auto: no incision candidates") == \
        "incision skipped automatically (no incision candidates)"
    assert decision_sentence("retraction", "override", "autonomous") == \
        "retraction edited by the robot (autonomous mode)"
    record = dataclasses.replace(make_record(2), decisions=(
        OperatorDecision("retraction", "approve", "console:op-1a2b3c4d/tab7"),
        OperatorDecision("incision", "skip", "auto: no incision candidates"),
        OperatorDecision("retraction", "approve", "autonomous")))
    caption = step_caption(record, 5)
    assert caption.startswith("step 2 of 4\n")
    assert "retraction approved by the operator" in caption and "op-1a2b3c4d" not in caption
    assert "by the robot (autonomous mode)" in caption and "no incision candidates" in caption
    assert " approve " not in f" {caption} " and "(console:" not in caption


def test_the_layers_and_the_legend_speak_the_surgeons_language() -> None:
    for style in LAYER_STYLES.values():
        assert not _developer_words(style.label + " " + style.info), style.label
    for entry in LEGEND:
        assert not _developer_words(entry.name + " " + entry.meaning), entry.name
    occluded = layer_style(vs.OCCLUSION)
    assert occluded.format(1.0) == "yes" and occluded.format(0.0) == "no"  # not "1.000"
    assert layer_style(vs.POSTERIOR_MEAN).format(0.734) == "73 %"
    assert layer_style(vs.ACQUISITION).format(0.12345) == "0.123"
    with pytest.raises(ValueError, match="unit"):
        dataclasses.replace(occluded, unit="furlongs")


def test_the_proposal_says_what_approve_does_in_words_and_square_centimetres() -> None:
    view = demo_view()
    text = proposal_text(view)
    assert text.startswith("**Retraction**") and "Approve will grasp" in text and "cm\u00b2" in text
    assert not _developer_words(text), text
    incision = proposal_text(dataclasses.replace(view, pending_gate="incision"))
    assert f"**{len(view.incision_candidates)} magenta points**" in incision and not _developer_words(incision)


# ------------------------------------------------------------------ q* and what lifts
def test_q_star_outside_what_lifts_is_said_in_the_proposal() -> None:
    view = demo_view()
    q = view.query_points[view.acquisition_index, :2]
    a, b, c = view.retraction_plane
    xy = view.tissue_vertices[:, :2]
    footprint = (xy.min(axis=0), xy.max(axis=0))
    inside = target_placement(q, (a, b, c), footprint, 0.0025)
    assert inside.inside and placement_note(inside) == ""  # the demo's q* is 10 mm inside the lifted side
    assert np.isclose(inside.distance_m, 0.01)
    assert "cannot put q* inside" not in proposal_text(view)
    # The same q* with the hinge moved past it: it now stays down, and the proposal says so.
    beyond = (a, b, float(q @ [a, b]) + 0.004)
    outside = target_placement(q, beyond, footprint, 0.0025)
    assert not outside.inside and np.isclose(outside.distance_m, -0.004)
    text = proposal_text(dataclasses.replace(view, retraction_plane=beyond))
    assert "**This plan cannot put q\\* inside what lifts" in text and "4 mm outside the blue region" in text
    on_hinge = proposal_text(dataclasses.replace(view, retraction_plane=(a, b, float(q @ [a, b]) - 0.001)))
    assert "on the hinge line (only 1 mm inside" in on_hinge
    off_tissue = target_placement(np.array([0.2, 0.0]), (1.0, 0.0, 0.0), footprint, 0.0025)
    assert not off_tissue.inside and "beyond the edge of the tissue" in placement_note(off_tissue)


def test_the_q_star_label_goes_where_no_candidate_is() -> None:
    star = np.array([0.0, 0.0])
    spacing = 0.005
    right = np.array([[dx, dy] for dx in (0.005, 0.01, 0.015) for dy in (-0.005, 0.0, 0.005)])
    away = geometry.clear_direction(star, right, 8 * spacing)
    assert away[0] < -0.5  # the candidates lie right of q*: the label goes left
    assert np.allclose(geometry.clear_direction(star, np.zeros((0, 2)), 8 * spacing), [1.0, 0.0])
    ring = np.array([[np.cos(t), np.sin(t)] for t in np.linspace(0, 2 * np.pi, 16, endpoint=False)
                     if not 0.2 < t < 1.4]) * 0.01  # every side but the upper right is taken
    assert geometry.clear_direction(star, ring, 8 * spacing) @ np.array([np.cos(0.8), np.sin(0.8)]) > 0.9


# ------------------------------------------------------------------ the camera's own projection
def _pinhole(points: np.ndarray, camera_to_scene: np.ndarray, k: CameraIntrinsics) -> np.ndarray:
    """An independent pinhole projection: x_c = R^T (p - t), (u, v) = (f_x x / z + c_x, f_y y / z + c_y)."""
    rotation, t = camera_to_scene[:3, :3], camera_to_scene[:3, 3]
    local = (np.asarray(points, dtype=np.float64) - t) @ rotation
    return np.column_stack([k.fx * local[:, 0] / local[:, 2] + k.cx, k.fy * local[:, 1] / local[:, 2] + k.cy])


def _frame(view: vs.ConsoleView) -> RGBDFrame:
    assert view.camera is not None
    k = view.camera.intrinsics
    return RGBDFrame(np.full((k.height, k.width), 0.2, np.float32), np.full((k.height, k.width, 3), 128, np.uint8), k,
                     view.camera.camera_to_scene)


def _mask(rgb: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    return np.all(rgb == colour, axis=-1)


def test_the_camera_panel_draws_the_plan_where_an_independent_pinhole_puts_it() -> None:
    view = dataclasses.replace(demo_view(), grasp_point=np.array([0.04, -0.03, 0.012]))
    k = CameraIntrinsics(640, 480, 520.0, 515.0, 330.0, 236.0)  # fx != fy, principal point off centre
    pose = look_at(np.array([0.05, -0.16, 0.14]), np.array([0.0, 0.0, 0.0]))
    view = dataclasses.replace(view, camera=CameraPose(k, pose))
    plan = plan_overlay(view)
    frame = _frame(view)
    rgb, _ = camera_panel_images(frame, plan=plan, min_width=k.width)  # no crop, no zoom: pixels are the image's
    assert rgb.shape == (480, 640, 3)
    # q*: a gold ring centred where the pinhole puts q* (drawn last: nothing covers it).
    (q_uv,) = _pinhole(view.query_points[view.acquisition_index][None], pose, k)
    v, u = np.nonzero(_mask(rgb, GOLD))
    assert len(u) > 30 and abs(np.median(u) - (q_uv[0] + 0.5)) <= 1.0 and abs(np.median(v) - (q_uv[1] + 0.5)) <= 1.0
    # The grasp point: a green disc there.
    (g_uv,) = _pinhole(view.grasp_point[None], pose, k)
    v, u = np.nonzero(_mask(rgb, GRASP_GREEN))
    assert len(u) > 10 and abs(u.mean() - (g_uv[0] + 0.5)) <= 1.0 and abs(v.mean() - (g_uv[1] + 0.5)) <= 1.0
    # The hinge line: blue pixels along the segment between its projected ends, and near nothing else.
    assert plan.hinge is not None and len(plan.lifted_outline) >= 3
    a, b, c = view.retraction_plane
    assert np.allclose(plan.hinge[:, :2] @ [a, b], c)  # the hinge line lies on the plane's line
    ends = _pinhole(plan.hinge, pose, k)
    blue = _mask(rgb, LIFT_BLUE)

    def blue_near(uv: np.ndarray, r: int) -> bool:
        u, v = (int(round(x)) for x in uv + 0.5)
        return bool(blue[max(v - r, 0):v + r + 1, max(u - r, 0):u + r + 1].any())

    along = [blue_near(ends[0] + t * (ends[1] - ends[0]), 1) for t in np.linspace(0.05, 0.95, 10)]
    assert sum(along) >= 7, along  # (a candidate dot or q*'s ring, drawn later, may cover a sample)
    assert blue.sum() < 0.05 * blue.size  # lines, not a fill
    # The lifted region's outline: its corners project where the pinhole puts them.
    corners = [blue_near(uv, 2) for uv in _pinhole(plan.lifted_outline, pose, k)]
    assert sum(corners) >= len(corners) - 1, corners
    # The incision candidates: a magenta dot at each (those not under q*'s ring or the grasp, drawn later).
    magenta = _mask(rgb, CANDIDATE_MAGENTA)
    hits = [magenta[int(v), int(u)] for u, v in _pinhole(view.query_points[view.incision_candidates], pose, k) + 0.5
            if 0 <= u < 640 and 0 <= v < 480 and min(np.hypot(u - q_uv[0], v - q_uv[1]),
                                                     np.hypot(u - g_uv[0], v - g_uv[1])) > 12]
    assert len(hits) > 10 and np.mean(hits) > 0.9


def test_the_plan_overlay_follows_the_view_and_its_caption_explains_the_turn() -> None:
    view = demo_view()
    plan = plan_overlay(view)
    assert np.allclose(plan.q_star, view.query_points[view.acquisition_index])
    assert len(plan.candidates) == len(view.incision_candidates) and plan.grasp is None
    empty = plan_overlay(dataclasses.replace(view, acquisition_index=None, retraction_plane=None,
                                             incision_candidates=np.zeros(0, np.int64)))
    assert empty.q_star is None and empty.hinge is None and len(empty.lifted_outline) == 0
    assert plan.key() != empty.key() and plan.key() == plan_overlay(view).key()
    caption = camera_caption(3, view.camera.intrinsics, plan)
    assert caption.startswith("Frame 3 (320 x 240, cropped to the tissue)")
    assert "as the camera sees it" in caption and "Camera view" in caption
    assert "blue lifted region" in caption and "magenta cuts" in caption


def test_the_camera_view_preset_is_the_depth_cameras_pose_and_field_of_view() -> None:
    view = demo_view()
    camera = view.camera
    viewpoint = geometry.camera_viewpoint(camera.camera_to_scene, camera.intrinsics.fy, camera.intrinsics.height,
                                          view.query_points.mean(axis=0))
    rotation, eye = camera.camera_to_scene[:3, :3], camera.camera_to_scene[:3, 3]
    assert np.allclose(viewpoint.eye, eye)
    forward = (viewpoint.target - viewpoint.eye) / np.linalg.norm(viewpoint.target - viewpoint.eye)
    assert np.allclose(forward, rotation[:, 2]) and np.allclose(viewpoint.up, -rotation[:, 1])
    assert np.isclose(viewpoint.fov_rad, np.deg2rad(55.0))  # the demo camera's vertical field of view
    # A scene point projects to the same place in the 3D view (a pinhole at the viewpoint with its fov).
    p = view.query_points[view.acquisition_index]
    right = np.cross(forward, viewpoint.up)
    local = np.array([(p - viewpoint.eye) @ right, (p - viewpoint.eye) @ -viewpoint.up, (p - viewpoint.eye) @ forward])
    f = 0.5 * camera.intrinsics.height / np.tan(viewpoint.fov_rad / 2)
    uv = [f * local[0] / local[2] + camera.intrinsics.width / 2, f * local[1] / local[2] + camera.intrinsics.height / 2]
    (expected,) = _pinhole(p[None], camera.camera_to_scene, camera.intrinsics)
    assert np.allclose(uv, expected, atol=0.6)  # the demo camera's principal point is the centre, to half a pixel


# ------------------------------------------------------------------ keyboard shortcuts
def test_the_shortcut_script_is_allowed_by_its_hash_and_shown_on_the_buttons() -> None:
    digest = base64.b64encode(hashlib.sha256(shortcuts.SCRIPT.encode()).digest()).decode()
    assert shortcuts.SCRIPT_HASH == f"'sha256-{digest}'" and shortcuts.SCRIPT_HASH in page_policy("127.0.0.1:8080")
    page = b"<!doctype html><html><head><title>x</title></head><body></body></html>"
    injected = shortcuts.with_shortcuts(page)
    script = re.search(rb"<head><script>(.*?)</script>", injected, flags=re.S)
    assert script is not None and script.group(1).decode() == shortcuts.SCRIPT
    with pytest.raises(ValueError, match="head"):
        shortcuts.with_shortcuts(b"<html><body></body></html>")
    labels = [s.label for s in shortcuts.SHORTCUTS]
    assert labels == ["EMERGENCY STOP (Esc)", "Approve (A)", "Skip (S)"]
    assert shortcuts.EMERGENCY_STOP.in_fields and not shortcuts.APPROVE.in_fields
    for shortcut in shortcuts.SHORTCUTS:
        assert json.dumps(shortcut.button) in shortcuts.SCRIPT and json.dumps(shortcut.key) in shortcuts.SCRIPT


# ------------------------------------------------------------------ the end of the run
def _records() -> list:
    first = dataclasses.replace(make_record(0), decisions=(
        OperatorDecision("retraction", "override", "console:op-1a2b3c4d/tab0"),
        OperatorDecision("retraction", "approve", "console:op-1a2b3c4d/tab0"),
        OperatorDecision("incision", "skip", "auto: no incision candidates")),
        metrics=StepMetrics(auprc=0.4, discs_left=3, incision_accuracy=None))
    second = dataclasses.replace(make_record(1), decisions=(
        OperatorDecision("retraction", "approve", "console:op-1a2b3c4d/tab0"),
        OperatorDecision("incision", "approve", "autonomous")),
        metrics=StepMetrics(auprc=0.6, discs_left=1, incision_accuracy=None))
    return [first, second]


def test_the_run_summary_counts_steps_discs_time_and_decisions() -> None:
    records = _records()
    summary = run_summary(iter(records), why="the 2-step limit was reached", discs_cut=2, elapsed_s=185.4,
                          session_id=4)
    assert (summary.steps, summary.discs_cut, summary.discs_left) == (2, 2, 1)
    assert np.isclose(summary.working_s, sum(r.total_seconds for r in records))
    assert summary.decisions == {("retraction", "override", "by the operator"): 1,
                                 ("retraction", "approve", "by the operator"): 2,
                                 ("incision", "skip", "automatically (no incision candidates)"): 1,
                                 ("incision", "approve", "by the robot (autonomous mode)"): 1}
    text = summary_markdown(summary)
    assert text.startswith("**Run finished** after 2 steps (the 2-step limit was reached).")
    assert "cut: 2; still attached: 1" in text and "3 min 05 s" in text
    assert "**Retraction decisions**: 2 approved, 1 edited" in text
    assert "1 approved by the robot (autonomous mode)" in text and "1 skipped automatically (no incision" in text
    assert "sessions export <session file> 4 <folder>" in text and not _developer_words(text)
    one = summary_markdown(run_summary(iter(records[:1]), why="the operator stopped the session", discs_cut=None,
                                       elapsed_s=4.0))
    assert "after 1 step (" in one and "cut: unknown" in one and "sessions export" not in one
    assert "**Decisions**: none" in summary_markdown(run_summary(iter(()), why="x", discs_cut=None, elapsed_s=0.0))
    download = json.loads(summary_file(summary, [{"step": 0}, {"step": 1}]))
    assert download["summary"]["steps"] == 2 and [s["step"] for s in download["steps"]] == [0, 1]
    assert {"gate": "incision", "kind": "approve", "who": "by the robot (autonomous mode)", "count": 1} in \
        download["summary"]["decisions"]


def test_demo_html_opened_from_disk_says_how_to_open_it() -> None:
    page = launcher("box <seed 7>", 8)
    assert "box &lt;seed 7&gt;" in page and "8 steps" in page and "0 to 7" in page
    assert "</b>, 1 step." in launcher("ellipsoid", 1)
    assert 'id="from-disk" hidden' in page and 'location.protocol === "file:"' in page
    assert "python3 -m http.server 8000" in page and "http://localhost:8000/demo.html" in page


def test_the_stored_step_notice_says_what_stays_live() -> None:
    """A stepped-back tab shows the stored step everywhere but the camera panel (the record keeps no camera
    image): its notice says so instead of claiming that nothing is live."""
    from bro_console.console.display_panel import stored_notice

    title, body = stored_notice(2, 5)
    assert title == "Viewing stored step 2: back to live"
    assert body.startswith("Nothing here is live but the camera image (step 5 is live")
    assert "Approve, Skip and edits are off" in body
