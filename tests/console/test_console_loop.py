"""The console driving the real dissection loop in headless Chromium: approve a step, e-stop, step-through."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import pytest

from bro_console.console.app import Console
from bro_console.console.controller import ConsoleController
from bro_console.console.scene import SceneOptions
from bro_console.loop.runner import LoopRunner
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

pytest.importorskip("playwright")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TIMEOUT_MS = 60_000


def _wait(predicate, timeout_s=60.0, what="condition"):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


@contextlib.contextmanager
def _serving(loop, store, **controller_options):
    """The console serving ``loop`` (controller started, with ``controller_options``) and a headless
    Chromium; yields (controller, browser)."""
    from playwright.sync_api import sync_playwright

    holder = {}
    console = Console(on_command=lambda c: holder["c"].on_command(c), port=0, print_url=False,
                      scene_options=SceneOptions(environment_map=None))
    controller = holder["c"] = ConsoleController(LoopRunner(loop, store, **controller_options), console)
    controller.start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
            try:
                yield controller, browser
            finally:
                browser.close()
    finally:
        controller.close()  # e-stops the loop and joins its threads
        console.stop()
        loop.events.close()


@contextlib.contextmanager
def _operated(loop, store, **controller_options):
    """``_serving`` plus one operator tab opened with the token URL; yields (page, controller)."""
    with _serving(loop, store, **controller_options) as (controller, browser):
        page = browser.new_context(viewport={"width": 1100, "height": 720}).new_page()
        page.goto(controller.console.url)
        page.get_by_role("button", name="Approve").wait_for(timeout=TIMEOUT_MS)
        yield page, controller


def test_operator_approves_a_step_then_emergency_stops(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=5, mc_samples=50, plane_samples=200, seed=2, confirm_empty_incisions=True)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        console = controller.console
        approve = page.get_by_role("button", name="Approve")
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        assert store.session(loop.session_id).n_steps == 0  # nothing happens before approval
        approve.click()
        _wait(lambda: loop.pending()[0] == "incision", what="the incision gate")
        approve.click()
        _wait(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        record = store.step(loop.session_id, 0)
        (tab,) = console.gate.operator_ids  # decisions carry the operator session and the tab
        assert {d.operator for d in record.decisions} == {f"console:{console.gate.session(tab).label}/tab{tab}"}
        # Step-through shows the stored step (nothing re-run).
        _wait(lambda: loop.pending()[0] == "retraction", what="the next retraction gate")
        page.get_by_role("button", name="EMERGENCY STOP").click()
        _wait(lambda: loop.emergency_stopped, what="the emergency stop")
        assert loop.driver._stopped.is_set() and loop.state == "stopped"
        assert store.session(loop.session_id).n_steps == 1
        page.get_by_text("EMERGENCY STOP - the arm is halted").first.wait_for(timeout=TIMEOUT_MS)


def test_operator_overrides_refusals_step_through_and_estop_mid_retraction(tmp_path, untrained_ensemble):
    """On the box scene: a plane that does not lift q* is refused with its reason shown; a valid plane
    moves the proposal; after a committed step the step-through shows it; an e-stop during the
    retraction motion aborts the step with nothing committed."""
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=5, mc_samples=50, plane_samples=200, seed=4, confirm_empty_incisions=True)
    # The box preset with a finer mesh and many load steps: a retraction slow enough to stop mid-way.
    scene = tmp_path / "slow_box.toml"
    scene.write_text((Path(__file__).parents[2] / "scenes" / "box.toml").read_text()
                     .replace("load_steps = 10", "load_steps = 60"))
    loop = simulated_loop(str(scene), 4, settings, store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        proposal = loop.pending()[1]
        # Half a millimetre lower offset: q* stays lifted; accepted, the pending plane moves.
        offset = page.get_by_label("Plane offset (mm)")
        lower = round(proposal.plane.offset * 1000.0 - 0.5, 1)
        offset.fill(f"{lower}")
        page.get_by_role("button", name="Apply plane").click()
        _wait(lambda: loop.pending()[1] is not proposal, what="an accepted plane override")
        overridden = loop.pending()[1]
        assert overridden.overridden and overridden.plane.offset < proposal.plane.offset
        _wait(lambda: abs(float(offset.input_value()) - overridden.plane.offset * 1000.0) < 0.06,
              what="the plane fields showing the accepted override")  # the planned value equals the typed one
        # Offset +150 mm: the lifted side a x + b y >= 0.15 m holds no query point, q* included.
        offset.fill("150")
        page.get_by_role("button", name="Apply plane").click()
        page.get_by_text("does not lift q*").first.wait_for(timeout=TIMEOUT_MS)
        assert loop.pending()[1] is overridden  # refused: the proposal is unchanged
        page.get_by_role("button", name="Approve").click()
        _wait(lambda: loop.pending()[0] == "incision", what="the incision gate")
        page.get_by_role("button", name="Approve").click()
        _wait(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        _wait(lambda: loop.pending()[0] == "retraction", what="the next retraction gate")
        page.get_by_role("button", name="Previous step").click()
        page.get_by_text("showing stored step 0").first.wait_for(timeout=TIMEOUT_MS)
        assert loop.step_index == 1 and store.session(loop.session_id).n_steps == 1  # nothing re-run
        page.get_by_role("button", name="Next step").click()  # back to the live step
        page.get_by_text("retraction proposed").first.wait_for(timeout=TIMEOUT_MS)
        # E-stop while the arm is moving.
        page.get_by_role("button", name="Approve").click()
        _wait(lambda: loop.state == "retracting" or controller.fault is not None, what="the retraction to start")
        assert controller.fault is None, controller.fault
        page.get_by_role("button", name="EMERGENCY STOP").click()
        _wait(lambda: loop.emergency_stopped, what="the emergency stop")
        _wait(lambda: controller.fault is not None, what="the interrupted step's fault")
        assert store.session(loop.session_id).n_steps == 1  # the interrupted step left nothing
        assert "emergency stop during the retraction" in (controller.fault or "")  # stopped mid-motion


def test_disconnect_mid_proposal_keeps_the_loop_waiting_and_viewers_watch(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=3, mc_samples=50, plane_samples=200, seed=2, confirm_empty_incisions=True)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    with _serving(loop, store) as (controller, browser):
        console = controller.console
        first = browser.new_context()
        page = first.new_page()
        page.goto(console.url)
        page.get_by_role("button", name="Approve").wait_for(timeout=TIMEOUT_MS)
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        proposal = loop.pending()[1]
        first.close()  # the operator's browser goes away mid-proposal
        time.sleep(1.0)
        assert loop.pending() == ("retraction", proposal) and store.session(loop.session_id).n_steps == 0
        viewer = browser.new_context().new_page()
        viewer.goto(f"http://127.0.0.1:{console.port}/")
        viewer.get_by_text("retraction proposed").first.wait_for(timeout=TIMEOUT_MS)
        again = browser.new_context().new_page()  # the operator comes back
        again.goto(console.url)
        approve = again.get_by_role("button", name="Approve")
        approve.wait_for(timeout=TIMEOUT_MS)
        approve.click()
        _wait(lambda: loop.pending()[0] == "incision", what="the incision gate")
        approve.click()
        _wait(lambda: store.session(loop.session_id).n_steps == 1, what="the step in the store")
        assert store.step(loop.session_id, 0).executed.q_star_index == proposal.q_star_index
        assert viewer.get_by_role("button", name="Approve").count() == 0  # the viewer still cannot act
