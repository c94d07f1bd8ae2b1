"""What only a browser shows (issue 22), in headless Chromium: the keyboard shortcuts (asserted on the loop and
the store), the camera-view preset, the autonomous banner, the proposal for viewers, the end-of-run summary
and its download, and demo.html opened from disk."""

from __future__ import annotations

import dataclasses
import functools
import http.server
import json
import queue
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import viser.transforms as vtf
from test_console_loop import _caught_up, _operated
from waits import screenshot, visible, visible_count, visible_text, wait_drawn, wait_until

from bro_console.console.app import Console
from bro_console.console.demo_view import demo_view
from bro_console.console.export import launcher
from bro_console.console.scene import SceneOptions
from bro_console.loop import commands as oc
from bro_console.loop.settings import LoopSettings
from bro_console.loop.shared_state import Decide
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

pytest.importorskip("playwright")
VIEWPORT = {"width": 1600, "height": 1000}


def _settings(**overrides) -> LoopSettings:
    base = dict(mode="supervised", max_steps=4, mc_samples=50, plane_samples=200, seed=2,
                confirm_empty_incisions=True)
    return LoopSettings(**{**base, **overrides})


def _enabled(page, name: str):
    """The visible button ``name`` once it is enabled (a new gate may hold it back a moment)."""
    button = visible(page.get_by_role("button", name=name), f"the {name} button")
    wait_until(button.is_enabled, what=f"the {name} button enabled")
    return button


def _decisions(loop) -> list:
    return [e for e in loop.command_log() if isinstance(e.command, Decide)]


def test_keys_approve_and_emergency_stop_wherever_the_focus_is(tmp_path, tiny_scene, untrained_ensemble, browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    handed_on: list = []  # every command the console hands to the controller
    with _operated(loop, store, browser, observe=handed_on.append) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        _enabled(page, "Approve (A)")  # each button shows its key
        visible(page.get_by_role("button", name="EMERGENCY STOP (Esc)"), "the E-STOP with its key")
        visible(page.get_by_role("button", name="Skip (S)"), "Skip with its key")
        # A letter typed into a field is a letter: "a" in the plane field approves nothing.
        page.get_by_label("Plane angle (deg)").focus()
        page.keyboard.press("a")
        # With the focus nowhere in particular (as after a click on the 3D view), "a" approves.
        page.evaluate("document.activeElement && document.activeElement.blur()")
        page.keyboard.press("a")
        wait_until(lambda: loop.pending()[0] == "incision", what="the approval the A key sent")
        assert [type(c) for c in handed_on if isinstance(c, (oc.Approve, oc.Skip))] == [oc.Approve]
        (decided,) = _decisions(loop)  # one approval: the "a" typed into the field sent nothing
        assert decided.result.accepted and (decided.command.decision.gate, decided.command.decision.kind) == \
            ("retraction", "approve")
        assert decided.command.decision.operator.startswith("console:")  # the tab's own click, not a forgery
        # Esc stops even with the focus in a field (the heat-map layer's selector here).
        page.get_by_role("combobox", name="Heat-map layer").focus()
        page.keyboard.press("Escape")
        wait_until(lambda: loop.emergency_stopped, what="the emergency stop from the Esc key")
        wait_until(lambda: loop.state == "stopped", what="the loop stopped")
        assert loop.driver.stopped and store.session(loop.session_id).n_steps == 0  # nothing was committed
        visible_text(page, "EMERGENCY STOP - the arm is halted")
        # Stopped, Approve is disabled and its key does nothing.
        wait_until(lambda: not page.get_by_role("button", name="Approve (A)").is_enabled(), what="Approve disabled")
        page.evaluate("document.activeElement && document.activeElement.blur()")
        page.keyboard.press("a")
        _caught_up(page, controller.console, min(controller.console.gate.operator_ids))  # a later round trip
        assert sum(isinstance(c, oc.Approve) for c in handed_on) == 1 and len(_decisions(loop)) == 1
        assert any(isinstance(c, oc.EmergencyStop) for c in handed_on)


def test_the_summary_panel_after_the_run_and_its_download(tmp_path, tiny_scene, untrained_ensemble, browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(max_steps=1), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        _enabled(page, "Approve").click()
        wait_until(lambda: loop.pending()[0] == "incision", what="the incision gate")
        _enabled(page, "Approve").click()
        visible_text(page, "Run finished")
        wait_until(lambda: loop.snapshot().finished, what="the loop finished")
        assert store.session(loop.session_id).n_steps == 1
        visible_text(page, "after 1 step (the 1-step limit was reached)")
        for line in ("Discs", "Time", "Retraction decisions", "Incision decisions", "Keep it"):
            visible_text(page, line)
        assert f"sessions export <session file> {loop.session_id} <folder>" in controller.console.summary.text.content
        with page.expect_download() as download:
            page.get_by_role("button", name="Download the run's record").click()
        record = json.loads(Path(download.value.path()).read_text())
        assert record["summary"]["steps"] == 1 and [s["step"] for s in record["steps"]] == [0]
        stored = store.step(loop.session_id, 0)
        assert [(d["gate"], d["kind"]) for d in record["steps"][0]["decisions"]] == \
            [(d.gate, d.kind) for d in stored.decisions]


@pytest.fixture(scope="module")
def console() -> Iterator[Console]:
    app = Console(on_command=queue.Queue().put, port=0, print_url=False,
                  scene_options=SceneOptions(environment_map=None))
    try:
        app.show(demo_view(2, latest_step=3))
        yield app
    finally:
        app.stop()


def _tab(browser, app: Console, url: str, ready: str) -> tuple[object, int]:
    before = set(app.server.get_clients())
    page = browser.new_context(viewport=VIEWPORT).new_page()
    page.goto(url)
    visible(page.get_by_role("button", name=ready), f"the {ready} button")
    (client_id,) = set(app.server.get_clients()) - before
    return page, client_id


def _gold(image: np.ndarray) -> np.ndarray:
    return (image[..., 0] > 200) & (image[..., 1] > 140) & (image[..., 2] < 90)


def test_the_camera_view_preset_looks_from_the_depth_camera(console, browser):
    app = console
    page, client_id = _tab(browser, app, app.url, "Camera view")
    camera = app.server.get_clients()[client_id].camera
    pose = app.view.camera.camera_to_scene
    page.get_by_role("button", name="Camera view").click()
    wait_until(lambda: np.allclose(camera.position, pose[:3, 3], atol=1e-4), what="the tab's camera at the camera's")
    wait_until(lambda: np.isclose(camera.fov, 2 * np.arctan2(120, app.view.camera.intrinsics.fy), atol=1e-4),
               what="the tab's field of view: the camera's")
    rotation = vtf.SO3(np.asarray(camera.wxyz)).as_matrix()  # viser cameras are OpenCV-style, like ours
    assert np.allclose(rotation[:, 2], pose[:3, 2], atol=1e-3) and np.allclose(rotation[:, 1], pose[:3, 1], atol=1e-3)
    # The star is drawn where the depth camera would see it: the canvas is the camera's picture, scaled.
    box = page.locator("canvas").first.bounding_box()
    star = np.asarray(app.scene.handles.star.position)
    local = rotation.T @ (star - np.asarray(camera.position))
    f = 0.5 * box["height"] / np.tan(camera.fov / 2)
    expected = np.array([box["width"] / 2 + f * local[0] / local[2], box["height"] / 2 + f * local[1] / local[2]])
    centre = np.array([box["x"], box["y"]]) + expected

    def near_star(image: np.ndarray) -> int:  # gold pixels within 5 % of the canvas height of where it should be
        v, u = np.nonzero(_gold(image))
        return int((np.hypot(u - centre[0], v - centre[1]) < 0.05 * box["height"]).sum())

    wait_drawn(lambda: screenshot(page), lambda image: near_star(image) > 20, "the gold star where the camera sees it")
    page.get_by_role("button", name="Operator view").click()
    wait_until(lambda: np.isclose(camera.fov, app.server.initial_camera.fov, atol=1e-4)
               and np.allclose(camera.up_direction, [0.0, 0.0, 1.0], atol=1e-3),
               what="Operator view to restore the default field of view and z up")
    page.context.close()


def test_the_autonomous_banner_and_the_viewers_proposal(console, browser):
    app = console
    live = app.view
    viewer, _ = _tab(browser, app, f"http://127.0.0.1:{app.port}/", "Top view")
    operator, _ = _tab(browser, app, app.url, "Approve")
    # A viewer reads what the operator is asked, read-only.
    visible_text(viewer, "Only the operator can approve or skip")
    visible_text(viewer, "Approve will grasp")
    assert viewer.get_by_role("button", name="Approve").count() == 0
    assert visible_count(operator, "Only the operator can approve") == 0  # the operator has the real panel
    try:
        app.show(dataclasses.replace(live, mode="autonomous", pending_gate=None, proposal_id=None))
        for page in (viewer, operator):
            visible_text(page, "AUTONOMOUS: the robot executes every retraction and incision without asking")
    finally:
        app.show(live)
    wait_until(lambda: visible_count(operator, "AUTONOMOUS: the robot executes") == 0, what="the banner gone")
    viewer.context.close()
    operator.context.close()


def test_demo_html_opened_from_disk_says_how_to_open_it(tmp_path, browser):
    (tmp_path / "demo.html").write_text(launcher("box seed 7", 8))
    (tmp_path / "index.html").write_text("<!doctype html><title>player</title><p>the player</p>")
    page = browser.new_context(viewport=VIEWPORT).new_page()
    page.goto((tmp_path / "demo.html").as_uri())
    visible_text(page, "This demo cannot play from a file opened on disk")
    visible_text(page, "python3 -m http.server 8000")
    assert page.locator("iframe").count() == 0  # no blank player
    # Served over http, the same page plays (the frame) and says nothing of the kind.
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        page.goto(f"http://127.0.0.1:{server.server_address[1]}/demo.html")
        page.frame_locator("iframe").get_by_text("the player").wait_for()
        assert visible_count(page, "This demo cannot play from a file opened on disk") == 0
    finally:
        server.shutdown()
        page.context.close()
