"""What the surgeon sees, driven in a real browser against the simulated loop: the camera panel, the arm
panel, per-tab step-through, and progress while a retraction is solved (issue 13)."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
from test_console_loop import TIMEOUT_MS, _operated, _wait

from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

pytest.importorskip("playwright")


def _settings(**overrides) -> LoopSettings:
    base = dict(mode="supervised", max_steps=4, mc_samples=50, plane_samples=200, seed=2,
                confirm_empty_incisions=True)
    return LoopSettings(**{**base, **overrides})


def test_camera_image_changes_after_a_retraction_and_arm_panel_matches_the_driver(tmp_path, tiny_scene,
                                                                                  untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        page.set_viewport_size({"width": 1600, "height": 1000})
        camera = controller.console.camera
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        _wait(lambda: camera.shown >= 1, what="the simulated camera's frame before the first step")
        at_rest = camera.image.image.copy()
        approve = page.get_by_role("button", name="Approve")
        approve.click()
        _wait(lambda: loop.pending()[0] == "incision", what="the incision gate")
        _wait(lambda: camera.caption.content.startswith("Frame 3"), what="the frame after the retraction")
        first = camera.image.image.copy()
        assert first.shape != at_rest.shape or np.abs(first.astype(int) - at_rest.astype(int)).max() > 0
        page.get_by_text("cropped to the tissue").first.wait_for(timeout=TIMEOUT_MS)
        # The arm panel shows the arm holding the tissue; its joints are the driver's to 1e-3 rad.
        joints = loop.driver.joint_state()
        text = ""
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            text = page.locator("body").inner_text()
            if "HOLDING" in text and all(name in text for name in joints.names):
                break
            time.sleep(0.2)
        for name, q in zip(joints.names, joints.positions):
            match = re.search(rf"{name}\s+(-?\d+\.\d+)\s*(rad|m)", text)
            assert match, f"{name} not in the arm panel"
            assert abs(float(match.group(1)) - q) <= 1e-3, (name, match.group(1), q)
        approve.click()
        _wait(lambda: loop.pending()[0] == "retraction", what="the next retraction gate")
        approve.click()
        _wait(lambda: loop.pending()[0] == "incision", what="the second incision gate")
        _wait(lambda: camera.caption.content.startswith("Frame 5"), what="the frame after the second retraction")
        second = camera.image.image
        assert first.shape != second.shape or np.abs(first.astype(int) - second.astype(int)).max() > 0
        assert store.session(loop.session_id).n_steps == 1  # the first step is recorded, the second pending


def test_a_tab_stepping_back_leaves_the_other_tabs_live(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        console = controller.console
        approve = page.get_by_role("button", name="Approve")
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        approve.click()
        _wait(lambda: loop.pending()[0] == "incision", what="the incision gate")
        approve.click()
        _wait(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        _wait(lambda: loop.pending()[0] == "retraction", what="step 1's gate")
        viewers = []
        for _ in range(2):
            before = set(console.server.get_clients())
            viewer = page.context.browser.new_context().new_page()
            viewer.goto(f"http://127.0.0.1:{console.port}/")
            viewer.get_by_text("Showing the live step.").first.wait_for(timeout=TIMEOUT_MS)
            (client_id,) = set(console.server.get_clients()) - before
            viewers.append((viewer, client_id))
        (a, a_id), (b, b_id) = viewers
        a.get_by_role("button", name="Previous step").click()
        a.get_by_text("stored step 0").first.wait_for(timeout=TIMEOUT_MS)
        _wait(lambda: console.showing_stored(a_id) == 0, what="tab A on stored step 0")
        time.sleep(1.0)
        assert console.showing_stored(b_id) is None and console.showing_stored(min(console.gate.operator_ids)) is None
        assert b.get_by_text("Showing the live step.").count() >= 1 and b.get_by_text("stored step 0").count() == 0
        assert page.get_by_text("stored step 0").count() == 0  # the operator's tab stays live too
        assert loop.step_index == 1 and store.session(loop.session_id).n_steps == 1  # nothing re-run
        # The operator moves on; A keeps its stored step, B follows the loop.
        approve.click()
        _wait(lambda: loop.pending()[0] == "incision", what="step 1's incision gate")
        time.sleep(1.0)
        assert console.showing_stored(a_id) == 0
        a.get_by_role("button", name="Back to live").click()
        _wait(lambda: console.showing_stored(a_id) is None, what="tab A back to live")


def test_progress_shows_during_the_solve_and_the_tissue_moves_before_it_ends(tmp_path, untrained_ensemble):
    """The box scene with 60 load steps: after Approve the status shows the stage with its elapsed time
    while the solver runs, and the tissue on screen moves before the solve has finished."""
    store = SessionStore(tmp_path / "s.db")
    scene = tmp_path / "slow_box.toml"
    scene.write_text((Path(__file__).parents[2] / "scenes" / "box.toml").read_text()
                     .replace("load_steps = 10", "load_steps = 60"))
    loop = simulated_loop(str(scene), 4, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        settled: list[tuple[int, int]] = []  # (load step, of) as the solver settles them
        drawn: list[tuple[str, int, int]] = []  # (loop state, newest settled step, of) at each frame drawn
        animate, on_frame = controller.console.animate, controller.port.on_motion_frame

        def settling(frame):
            settled.append((frame.index, frame.count))
            return on_frame(frame)

        def recording(*args, **kwargs):
            drawn.append((loop.state, *(settled[-1] if settled else (0, 1))))
            return animate(*args, **kwargs)

        loop.driver.stream_motion(settling)  # observe the solver's frames, then hand them on as before
        controller.console.animate = recording  # type: ignore[method-assign]  # observe, then draw as before
        stamps: dict[str, float] = {}
        on_command, show_progress = controller.on_command, controller.console.status.show_progress

        def command_arrives(command):
            stamps.setdefault(type(command).__name__, time.monotonic())
            return on_command(command)

        def progress_shown(stage, *args, **kwargs):
            if stage is not None:
                stamps.setdefault("progress", time.monotonic())
            return show_progress(stage, *args, **kwargs)

        controller.console._on_command = command_arrives  # type: ignore[method-assign]  # the console's callback
        controller.console.status.show_progress = progress_shown  # type: ignore[method-assign]
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        clicked = time.monotonic()
        page.get_by_role("button", name="Approve").click()
        # The click is acknowledged in the panel at once, then the plan being executed is shown.
        page.get_by_text(re.compile("sent to the loop|Executing")).first.wait_for(timeout=TIMEOUT_MS)
        acknowledged_after_s = time.monotonic() - clicked
        # The first stage's line (planning the path, then retracting), with its elapsed time.
        page.get_by_text(re.compile(r"(planning the arm's path|retracting the tissue) \(\d+\.\d s")).first.wait_for(
            timeout=TIMEOUT_MS)
        seen_after_s = time.monotonic() - clicked
        page.get_by_text(re.compile(r"retracting the tissue \(\d+\.\d s, \d+ %")).first.wait_for(timeout=TIMEOUT_MS)
        _wait(lambda: loop.pending()[0] == "incision", what="the incision gate")
        # Some frame was drawn while the loop was still retracting and the solver had load steps to go.
        during = [(index, count) for state, index, count in drawn if state == "retracting" and index < count]
        assert during, f"no frame was drawn while the solver was still running ({len(drawn)} drawn)"
        server_s = stamps["progress"] - stamps["Approve"]
        assert server_s > 0  # the progress line follows the approval, it is not left over from before
        print(f"acknowledged {acknowledged_after_s:.2f} s, stage line {seen_after_s:.2f} s after the click; "
              f"server side: Approve received -> progress line sent {server_s:.3f} s")
