"""The console driving the real dissection loop in headless Chromium: approve a step, e-stop, step-through."""

from __future__ import annotations

import contextlib
import gc
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from waits import close_contexts, visible_text, wait_until

from bro_console.console.app import Console
from bro_console.console.controller import ConsoleController
from bro_console.console.rules import MIN_DWELL_S, STALL_STEPS
from bro_console.console.scene import SceneOptions
from bro_console.loop.composition import LoopParts, build_loop
from bro_console.loop.runner import LoopRunner
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.records import SessionInfo
from bro_console.robot.driver import MotionFrame, MotionListener
from bro_console.robot.sim_driver import SimDriver
from bro_console.sim.config import load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.store import SessionStore

pytest.importorskip("playwright")
TIMEOUT_MS = 90_000


def _pid(loop) -> tuple[int, int]:
    """The id (gate, revision) of the proposal pending now, as the console's commands name it."""
    snap = loop.snapshot()
    return snap.gate_id, snap.revision


def _caught_up(page, console: Console, client_id: int) -> None:
    """Wait until tab ``client_id`` (``page``) has applied everything the server sent it so far: it presses its
    own "Top view" and the server sees its camera arrive there (a tab applies messages in order, so its
    camera report follows every update sent before the camera move)."""
    eye, _ = console.scene.framing("top")
    page.get_by_role("button", name="Top view").click()
    wait_until(lambda: np.allclose(console.server.get_clients()[client_id].camera.position, eye, atol=1e-3),
               what=f"tab {client_id} to report the top view's camera")


def _handed_on(holder: dict, observe: Callable[[object], None] | None) -> Callable[[object], None]:
    """The console's command callback: ``observe`` (if given) sees each command, then the controller gets it."""
    def on_command(command: object) -> None:
        if observe is not None:
            observe(command)
        holder["c"].on_command(command)
    return on_command


@contextlib.contextmanager
def _serving(loop, store, browser=None, observe: Callable[[object], None] | None = None, world=None,
             min_dwell_s: float = MIN_DWELL_S, stall_steps: int = STALL_STEPS):
    """The console serving ``loop`` (controller started) for the module's headless Chromium (or none); yields
    (controller, browser) and closes every tab opened in it. ``observe`` sees every command the console
    hands to the controller, first; ``world``: the scene drawn (default: the simulated driver's);
    ``min_dwell_s``, ``stall_steps``: the console's rules."""
    holder: dict = {}
    console = Console(on_command=_handed_on(holder, observe), port=0, print_url=False,
                      scene_options=SceneOptions(environment_map=None), min_dwell_s=min_dwell_s)
    controller = holder["c"] = ConsoleController(LoopRunner(loop, store, world=world), console,
                                                 stall_steps=stall_steps)
    controller.start()
    try:
        try:
            yield controller, browser
        finally:
            if browser is not None:
                close_contexts(browser)
    finally:
        controller.close()  # e-stops the loop and joins its threads
        console.stop()
        loop.events.close()


@contextlib.contextmanager
def _operated(loop, store, browser, observe: Callable[[object], None] | None = None, world=None,
              min_dwell_s: float = MIN_DWELL_S, stall_steps: int = STALL_STEPS):
    """``_serving`` plus one operator tab opened with the token URL; yields (page, controller)."""
    with _serving(loop, store, browser, observe, world, min_dwell_s, stall_steps) as (controller, browser):
        page = browser.new_context(viewport={"width": 1100, "height": 720}).new_page()
        page.goto(controller.console.url)
        page.get_by_role("button", name="Approve").wait_for(timeout=TIMEOUT_MS)
        yield page, controller


def test_operator_approves_a_step_then_emergency_stops(tmp_path, tiny_scene, untrained_ensemble, browser):
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=5, mc_samples=50, plane_samples=200, seed=2, confirm_empty_incisions=True)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        console = controller.console
        approve = page.get_by_role("button", name="Approve")
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        assert store.session(loop.session_id).n_steps == 0  # nothing happens before approval
        approve.click()
        wait_until(lambda: loop.pending()[0] == "incision", what="the incision gate")
        approve.click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        record = store.step(loop.session_id, 0)
        (tab,) = console.gate.operator_ids  # decisions carry the operator session and the tab
        assert {d.operator for d in record.decisions} == {f"console:{console.gate.session(tab).label}/tab{tab}"}
        # Step-through shows the stored step (nothing re-run).
        wait_until(lambda: loop.pending()[0] == "retraction", what="the next retraction gate")
        page.get_by_role("button", name="EMERGENCY STOP").click()
        wait_until(lambda: loop.emergency_stopped, what="the emergency stop")
        assert loop.driver.stopped and loop.state == "stopped"
        assert store.session(loop.session_id).n_steps == 1
        visible_text(page, "EMERGENCY STOP - the arm is halted")


class _ArmThatWaitsMidRetraction(SimDriver):
    """The simulated arm, slowed as a real one is: from retraction ``from_retraction`` on (counted from 1), it
    holds still after the first settled load step until ``released()`` (by default: until an emergency stop
    arrives; at most the wait's timeout). With the default the simulator's own abort check before the next load
    step then ends the motion, so "an e-stop during the motion" is certain to land during the motion, and
    anything the console shows only mid-motion is certain to be on screen while the test looks for it,
    however slow or fast the machine is."""

    def __init__(self, sim: SimulatedDissection, from_retraction: int = 2,
                 released: Callable[[], bool] | None = None) -> None:
        super().__init__(sim)
        self.retractions_started = 0
        self.waiting_mid_motion = threading.Event()
        self._from_retraction = from_retraction
        self._released = released if released is not None else (lambda: self.stopped)

    def execute_retraction(self, trajectory) -> None:
        self.retractions_started += 1
        super().execute_retraction(trajectory)

    def stream_motion(self, listener: MotionListener | None) -> None:
        def held(frame: MotionFrame) -> None:
            if listener is not None:
                listener(frame)
            if frame.index == 1 and self.retractions_started >= self._from_retraction:
                self.waiting_mid_motion.set()
                wait_until(lambda: self._released() or self.stopped, what="the release of the arm mid-retraction")

        super().stream_motion(held)


def _loop_with_a_slow_arm(scene: str, seed: int, settings: LoopSettings, store: SessionStore, classifier,
                          **arm: Any):
    """:func:`simulated_loop` with :class:`_ArmThatWaitsMidRetraction` (given ``arm``'s keywords) as its driver."""
    sim = SimulatedDissection.sample(load_scene_config(scene), seed)
    info = SessionInfo(scene=scene, settings={"scene_seed": seed}, seed=settings.seed, robot_backend="sim")
    parts = LoopParts(_ArmThatWaitsMidRetraction(sim, **arm), sim.query_points, info)
    return build_loop(parts, settings, store=store, classifier=classifier)


def test_operator_overrides_refusals_step_through_and_estop_mid_retraction(tmp_path, untrained_ensemble, browser):
    """On the box scene: a plane that does not lift q* is refused with its reason shown; a valid plane
    moves the proposal; after a committed step the step-through shows it; an e-stop during the
    retraction motion aborts the step with nothing committed."""
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=5, mc_samples=50, plane_samples=200, seed=4, confirm_empty_incisions=True)
    loop = _loop_with_a_slow_arm("box", 4, settings, store, untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        proposal = loop.pending()[1]
        # Half a millimetre lower offset: q* stays lifted; accepted, the pending plane moves.
        offset = page.get_by_label("Plane offset (mm)")
        lower = round(proposal.plane.offset * 1000.0 - 0.5, 1)
        offset.fill(f"{lower}")
        page.get_by_role("button", name="Apply plane").click()
        wait_until(lambda: loop.pending()[1] is not proposal, what="an accepted plane override")
        overridden = loop.pending()[1]
        assert overridden.overridden and overridden.plane.offset < proposal.plane.offset
        # The panel redrawn for the accepted override (its plane fields first, then this line): a value typed
        # before it arrived would be overwritten by it.
        visible_text(page, "operator override")
        assert abs(float(offset.input_value()) - overridden.plane.offset * 1000.0) < 0.06  # planned = typed
        # Offset +150 mm: the lifted side a x + b y >= 0.15 m holds no query point, q* included.
        offset.fill("150")
        page.get_by_role("button", name="Apply plane").click()
        visible_text(page, "does not lift q*")
        assert loop.pending()[1] is overridden  # refused: the proposal is unchanged
        page.get_by_role("button", name="Approve").click()
        wait_until(lambda: loop.pending()[0] == "incision", what="the incision gate")
        page.get_by_role("button", name="Approve").click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        wait_until(lambda: loop.pending()[0] == "retraction", what="the next retraction gate")
        page.get_by_role("button", name="Previous step").click()
        visible_text(page, "showing stored step 0")
        assert loop.step_index == 1 and store.session(loop.session_id).n_steps == 1  # nothing re-run
        page.get_by_role("button", name="Next step").click()  # back to the live step
        visible_text(page, "retraction proposed")
        # E-stop while the arm is moving.
        page.get_by_role("button", name="Approve").click()
        wait_until(lambda: loop.state == "retracting" or controller.fault is not None, what="the retraction to start")
        assert controller.fault is None, controller.fault
        wait_until(loop.driver.waiting_mid_motion.is_set, what="the arm mid-retraction")
        page.get_by_role("button", name="EMERGENCY STOP").click()
        wait_until(lambda: loop.emergency_stopped, what="the emergency stop")
        wait_until(lambda: controller.fault is not None, what="the interrupted step's fault")
        assert store.session(loop.session_id).n_steps == 1  # the interrupted step left nothing
        assert "emergency stop during the retraction" in (controller.fault or "")  # stopped mid-motion


def test_disconnect_mid_proposal_keeps_the_loop_waiting_and_viewers_watch(tmp_path, tiny_scene, untrained_ensemble,
                                                                          browser):
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=3, mc_samples=50, plane_samples=200, seed=2, confirm_empty_incisions=True)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    with _serving(loop, store, browser) as (controller, browser):
        console = controller.console
        first = browser.new_context()
        page = first.new_page()
        page.goto(console.url)
        page.get_by_role("button", name="Approve").wait_for(timeout=TIMEOUT_MS)
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        proposal = loop.pending()[1]
        first.close()  # the operator's browser goes away mid-proposal
        wait_until(lambda: not console.gate.operator_ids and not console.server.get_clients(),
                   what="the server to see the operator's tab go")
        assert loop.pending() == ("retraction", proposal) and store.session(loop.session_id).n_steps == 0
        viewer = browser.new_context().new_page()
        viewer.goto(f"http://127.0.0.1:{console.port}/")
        visible_text(viewer, "retraction proposed")
        again = browser.new_context().new_page()  # the operator comes back
        again.goto(console.url)
        approve = again.get_by_role("button", name="Approve")
        approve.wait_for(timeout=TIMEOUT_MS)
        approve.click()
        wait_until(lambda: loop.pending()[0] == "incision", what="the incision gate")
        approve.click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="the step in the store")
        assert store.step(loop.session_id, 0).executed.q_star_index == proposal.q_star_index
        assert viewer.get_by_role("button", name="Approve").count() == 0  # the viewer still cannot act


def test_a_started_console_keeps_what_it_was_built_from_out_of_full_collections(tmp_path, tiny_scene,
                                                                               untrained_ensemble):
    """Issue 24: a full garbage collection holds the interpreter lock while it scans every tracked object (the
    E-STOP's thread waits too). Once the console has started, what it was built from is frozen out of the
    collector's reach: the objects a full collection still scans are a small fraction of those."""
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=2, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    with _serving(loop, store):
        frozen, scanned = gc.get_freeze_count(), len(gc.get_objects())
        assert frozen > 100_000  # torch, viser, the scene, the classifier
        assert scanned < frozen / 5, (scanned, frozen)
