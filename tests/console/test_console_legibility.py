"""What the surgeon sees, driven in a real browser against the simulated loop: the camera panel, the arm
panel, per-tab step-through, and progress while a retraction is solved (issue 13)."""

from __future__ import annotations

import re
import threading
import time

import numpy as np
import pytest
from test_console_loop import _caught_up, _loop_with_a_slow_arm, _operated, _pid, _serving
from waits import visible_count, visible_text, wait_until

from bro_console.loop import commands as oc
from bro_console.loop.command_meaning import Accepted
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
    """Without a browser: what the console sends for the camera and arm panels (the panels' server-side
    content); the approvals go to the loop's port (no tab is open to click)."""
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _serving(loop, store) as (controller, _):
        camera, arm = controller.console.camera, controller.console.arm

        def approve(gate: str) -> None:
            wait_until(lambda: loop.pending()[0] == gate, what=f"the {gate} gate")
            gate_id, revision = _pid(loop)
            assert controller.port.send(oc.Approve(gate=gate, proposal_id=(gate_id, revision))) == Accepted()

        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        wait_until(lambda: camera.shown >= 1, what="the simulated camera's frame before the first step")
        at_rest = camera.image.image.copy()
        approve("retraction")
        wait_until(lambda: loop.pending()[0] == "incision", what="the incision gate")
        wait_until(lambda: camera.caption.content.startswith("Frame 3"), what="the frame after the retraction")
        first = camera.image.image.copy()
        assert first.shape != at_rest.shape or np.abs(first.astype(int) - at_rest.astype(int)).max() > 0
        assert "cropped to the tissue" in camera.caption.content
        # The arm panel shows the arm holding the tissue; its joints are the driver's to 1e-3 rad.
        joints = loop.driver.joint_state()
        wait_until(lambda: arm.readout is not None and arm.readout.state.startswith("HOLDING"), 30,
                   "the arm panel holding the tissue")
        html = arm.table.content
        assert "HOLDING" in html
        for name, q in zip(joints.names, joints.positions):
            match = re.search(rf'data-joint="{name}"[^>]*>(-?\d+\.\d+) (rad|m)', html)
            assert match, f"{name} not in the arm panel"
            assert abs(float(match.group(1)) - q) <= 1e-3, (name, match.group(1), q)
        approve("incision")
        approve("retraction")
        wait_until(lambda: loop.pending()[0] == "incision", what="the second incision gate")
        # Frames: the first, before and after each retraction, and one of the released tissue once step 0 is
        # over (if the console drew it before the approval): from the fifth on, every frame is step 1's.
        wait_until(lambda: int(camera.caption.content.split()[1]) >= 5, what="a frame of step 1")
        second = camera.image.image
        assert first.shape != second.shape or np.abs(first.astype(int) - second.astype(int)).max() > 0
        assert store.session(loop.session_id).n_steps == 1  # the first step is recorded, the second pending


def test_a_tab_stepping_back_leaves_the_other_tabs_live(tmp_path, tiny_scene, untrained_ensemble, browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        console = controller.console
        approve = page.get_by_role("button", name="Approve")
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        approve.click()
        wait_until(lambda: loop.pending()[0] == "incision", what="the incision gate")
        approve.click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        wait_until(lambda: loop.pending()[0] == "retraction", what="step 1's gate")
        viewers = []
        for _ in range(2):
            before = set(console.server.get_clients())
            viewer = browser.new_page()
            viewer.goto(f"http://127.0.0.1:{console.port}/")
            viewer.get_by_role("button", name="Previous step").wait_for(timeout=90_000)  # its display panel
            (client_id,) = set(console.server.get_clients()) - before
            viewers.append((viewer, client_id))
        (a, a_id), (b, b_id) = viewers
        a.get_by_role("button", name="Previous step").click()
        visible_text(a, "stored step 0")
        wait_until(lambda: console.showing_stored(a_id) == 0, what="tab A on stored step 0")
        assert console.showing_stored(b_id) is None and console.showing_stored(min(console.gate.operator_ids)) is None
        for tab, tab_id in ((b, b_id), (page, min(console.gate.operator_ids))):
            _caught_up(tab, console, tab_id)  # B and the operator have applied all that was sent before
        assert b.get_by_text("Showing the live step.").count() >= 1 and visible_count(b, "stored step 0") == 0
        assert visible_count(page, "stored step 0") == 0  # the operator's tab stays live too
        assert loop.step_index == 1 and store.session(loop.session_id).n_steps == 1  # nothing re-run
        # The operator moves on; A keeps its stored step, B follows the loop.
        approve.click()
        wait_until(lambda: loop.pending()[0] == "incision", what="step 1's incision gate")
        wait_until(lambda: console.view is not None and console.view.pending_gate == "incision",
                   what="the console to draw the incision gate")
        assert console.showing_stored(a_id) == 0
        a.get_by_role("button", name="Back to live").click()
        wait_until(lambda: console.showing_stored(a_id) is None, what="tab A back to live")


def test_progress_shows_during_the_solve_and_the_tissue_moves_before_it_ends(tmp_path, untrained_ensemble, browser):
    """The box scene: after Approve the status shows the stage with its elapsed time and the fraction of
    load steps settled while the solver runs, and the tissue on screen moves before the solve has finished.

    The arm holds still after the first settled load step until the page has shown "% done" (however fast
    the machine solves, the line is on screen while the test looks for it), then goes on."""
    store = SessionStore(tmp_path / "s.db")
    released = threading.Event()
    loop = _loop_with_a_slow_arm("box", 4, _settings(), store, untrained_ensemble, from_retraction=1,
                                 released=released.is_set)
    stamps: dict[str, float] = {}

    def command_arrives(command) -> None:  # the console hands each command on: the time it arrived
        stamps.setdefault(type(command).__name__, time.monotonic())

    with _operated(loop, store, browser, observe=command_arrives) as (page, controller):
        drawn: list[tuple[str, float | None]] = []  # (loop state, fraction of load steps settled) per frame drawn
        animate, show_progress = controller.console.animate, controller.console.status.show_progress

        def recording(*args, **kwargs):
            stage = controller.progress.current()  # the newest load step the solver settled, as a fraction
            drawn.append((loop.state, None if stage is None else stage.fraction))
            return animate(*args, **kwargs)

        def progress_shown(stage, *args, **kwargs):
            if stage is not None:
                stamps.setdefault("progress", time.monotonic())
            return show_progress(stage, *args, **kwargs)

        controller.console.animate = recording  # type: ignore[method-assign]  # observe, then draw as before
        controller.console.status.show_progress = progress_shown  # type: ignore[method-assign]
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        clicked = time.monotonic()
        page.get_by_role("button", name="Approve").click()
        # The click is acknowledged in the panel at once, then the plan being executed is shown.
        visible_text(page, re.compile("sent to the loop|Executing"))
        acknowledged_after_s = time.monotonic() - clicked
        # The first stage on the status line (planning the path, then retracting), its elapsed time below.
        visible_text(page, re.compile(r"step \d+: (planning the arm's path|retracting the tissue)"))
        visible_text(page, re.compile(r"\d+\.\d s so far"))
        seen_after_s = time.monotonic() - clicked
        try:
            assert loop.driver.waiting_mid_motion.wait(90), "the arm never reached its first load step"
            visible_text(page, re.compile(r"\d+\.\d s so far, \d+ % done"))
        finally:
            released.set()
        wait_until(lambda: loop.pending()[0] == "incision", what="the incision gate")
        # Some frame was drawn while the loop was still retracting and the solver had load steps to go.
        during = [fraction for state, fraction in drawn if state == "retracting" and fraction is not None
                  and fraction < 1.0]
        assert during, f"no frame was drawn while the solver was still running ({len(drawn)} drawn)"
        server_s = stamps["progress"] - stamps["Approve"]
        assert server_s > 0  # the progress line follows the approval, it is not left over from before
        print(f"acknowledged {acknowledged_after_s:.2f} s, stage line {seen_after_s:.2f} s after the click; "
              f"server side: Approve received -> progress line sent {server_s:.3f} s")
