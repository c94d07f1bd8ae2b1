"""The console driving the real dissection loop in headless Chromium: approve a step, e-stop, step-through."""

from __future__ import annotations

import time

import pytest

from bro_console.console.app import Console
from bro_console.console.controller import ConsoleController
from bro_console.console.scene import SceneOptions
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


def test_operator_approves_a_step_then_emergency_stops(tmp_path, tiny_scene, untrained_ensemble):
    from playwright.sync_api import sync_playwright

    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=5, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    holder = {}
    console = Console(on_command=lambda c: holder["c"].on_command(c), port=0, print_url=False,
                      scene_options=SceneOptions(environment_map=None))
    controller = holder["c"] = ConsoleController(loop, console, store=store)
    controller.start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
            page = browser.new_context(viewport={"width": 1100, "height": 720}).new_page()
            page.goto(console.url)
            approve = page.get_by_role("button", name="Approve")
            approve.wait_for(timeout=TIMEOUT_MS)
            _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
            assert store.session(loop.session_id).n_steps == 0  # nothing happens before approval
            approve.click()
            _wait(lambda: loop.pending()[0] == "incision", what="the incision gate")
            approve.click()
            _wait(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
            record = store.step(loop.session_id, 0)
            assert {d.operator for d in record.decisions} == {f"console:{next(iter(console.gate.operator_ids))}"}
            # Step-through shows the stored step (nothing re-run).
            _wait(lambda: loop.pending()[0] == "retraction", what="the next retraction gate")
            page.get_by_role("button", name="EMERGENCY STOP").click()
            _wait(lambda: loop.emergency_stopped, what="the emergency stop")
            controller.join(timeout_s=30)
            assert loop.driver._stopped.is_set() and loop.state == "stopped"
            assert store.session(loop.session_id).n_steps == 1
            page.get_by_text("EMERGENCY STOP - the arm is halted").first.wait_for(timeout=TIMEOUT_MS)
            browser.close()
    finally:
        if not loop.emergency_stopped:
            loop.emergency_stop()
        console.stop()
        loop.events.close()
