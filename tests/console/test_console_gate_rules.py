"""Issue 22: the console never disagrees with itself. Driven in Debian's headless Chromium, asserting on the
session store: a stepped-back tab cannot decide (its buttons are off, a forged command is refused and
audited), a decision sent within the dwell is refused, every glyph and the camera frame are the current
state's after a pause, an E-STOP and the end of the run, a refusal goes with its proposal, and an
auto-skipped incision is said on screen."""

from __future__ import annotations

import re

import numpy as np
import pytest
from test_console_interaction import _settings, _tab
from test_console_loop import TIMEOUT_MS, _operated, _pid
from waits import visible, visible_count, visible_text, wait_until

from bro_console.console.live_feeds import CameraFeed
from bro_console.loop import commands as oc
from bro_console.loop.gates import NO_CANDIDATES
from bro_console.loop.shared_state import Decide
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

pytest.importorskip("playwright")


def _refused_decisions(loop) -> list:
    """The decisions the loop refused so far, from its audit trail (oldest first)."""
    return [e for e in loop.command_log() if isinstance(e.command, Decide) and not e.result.accepted]


def _retraction_decisions(store, session_id: int, step: int) -> list[tuple[str, str]]:
    return [(d.kind, d.operator) for d in store.step(session_id, step).decisions if d.gate == "retraction"]


def _camera_is_now(controller) -> bool:
    """The camera panel shows a frame of the world as it is now (with the view's marks), not an older one."""
    fresh = CameraFeed()
    frame = controller.port.first_frame()
    assert frame is not None  # the simulator renders freely
    fresh.on_frame(frame)
    drawn: list = []
    assert fresh.draw_if_changed(controller.console.view, controller.port.tool_tip_pixel,
                                 lambda rgb, depth, caption: drawn.append(rgb))
    return bool(np.array_equal(controller.console.camera.image.image, drawn[0]))


def test_a_stepped_back_tab_cannot_decide_and_a_forged_decision_is_refused(tmp_path, tiny_scene, untrained_ensemble,
                                                                           browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(confirm_empty_incisions=True), store=store,
                          classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        console, tab = controller.console, _tab(controller)
        approve, skip = page.get_by_role("button", name="Approve"), page.get_by_role("button", name="Skip")
        for gate in ("retraction", "incision"):
            wait_until(lambda: loop.pending()[0] == gate, what=f"step 0's {gate} gate")
            approve.click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        wait_until(lambda: loop.pending()[0] == "retraction", what="step 1's retraction gate")
        page.get_by_role("button", name="Previous step").click()
        banner = "Viewing stored step 0: back to live"
        visible_text(page, banner)
        wait_until(lambda: visible_count(page, banner) >= 2, what="the banner over the 3D view too")  # two places
        wait_until(lambda: approve.is_disabled() and skip.is_disabled(), what="Approve and Skip disabled")
        assert page.get_by_label("Plane offset (mm)").is_disabled()
        # The proposal panel does not describe the live proposal beside the stored step's 3D view.
        visible_text(page, "not the live proposal: live step 1's retraction proposal is waiting")
        assert visible_count(page, "Approve will grasp") == 0
        # A decision sent anyway (as if the disabled button had been pressed), with what the panel had drawn.
        controller.on_command(oc.Approve(client_id=tab, step=loop.step_index, gate="retraction", proposal_id=_pid(loop)))
        visible_text(page, "this tab shows stored step 0")
        (refused,) = _refused_decisions(loop)
        assert refused.command.decision.on_screen.stored_step == 0 and "stored step 0" in refused.result.reason
        assert loop.pending()[0] == "retraction"
        page.get_by_role("button", name="Back to live").click()
        wait_until(lambda: console.showing_stored(tab) is None, what="the tab back to live")
        wait_until(lambda: visible_count(page, banner) == 0, what="the banner and the overlay gone")
        visible_text(page, "Approve will grasp")  # the live proposal's text again
        approve.click()  # enabled once the live proposal has been on screen for the dwell
        wait_until(lambda: loop.pending()[0] == "incision", what="step 1's incision gate")
        approve.click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 2, what="step 1 in the store")
        operator = f"console:{console.gate.session(tab).label}/tab{tab}"
        assert _retraction_decisions(store, loop.session_id, 1) == [("approve", operator)]  # the live click only
        assert store.step(loop.session_id, 1).decisions[0].payload["on_screen_s"] >= 1.0


def test_a_decision_sent_within_the_dwell_is_refused_and_approve_counts_down(tmp_path, tiny_scene,
                                                                              untrained_ensemble, browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser, min_dwell_s=5.0) as (page, controller):
        tab = _tab(controller)
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        planned = loop.pending()[1]
        other = (planned.q_star_index + len(loop.query_points) // 2) % len(loop.query_points)
        # An override makes a new proposal (revision 1), drawn now; an Approve of it at once is too early.
        controller.on_command(oc.PickQueryPoint(client_id=tab, step=0, index=other, gate="retraction", edit=True,
                                                proposal_id=_pid(loop)))
        assert _pid(loop)[1] == 1
        controller.on_command(oc.Approve(client_id=tab, step=0, gate="retraction", proposal_id=_pid(loop)))
        notice = visible_text(page, "decisions need 5.0 s")
        assert "this proposal has been on screen 0." in notice.inner_text()
        (refused,) = _refused_decisions(loop)
        assert refused.command.decision.on_screen.on_screen_s < 5.0
        assert loop.pending()[0] == "retraction" and loop.driver.last_motion() is None  # nothing moved
        approve = page.get_by_role("button", name="Approve")
        assert visible(page.get_by_role("button", name=re.compile(r"^Approve \(A\) \d s$")), "Approve counting down")
        assert approve.is_disabled()
        approve.click()  # Playwright waits until it is enabled: after the count
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        kinds = [d.kind for d in store.step(loop.session_id, 0).decisions if d.gate == "retraction"]
        assert kinds == ["override", "approve"]  # nothing of the early Approve
        assert store.step(loop.session_id, 0).decisions[1].payload["on_screen_s"] >= 5.0


def test_after_pause_e_stop_and_the_end_the_glyphs_and_camera_are_the_state_now(tmp_path, tiny_scene,
                                                                                untrained_ensemble, browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(max_steps=2, confirm_empty_incisions=True), store=store,
                          classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        console = controller.console
        handles = console.scene.handles
        approve = page.get_by_role("button", name="Approve")
        for gate in ("retraction", "incision"):
            wait_until(lambda: loop.pending()[0] == gate, what=f"step 0's {gate} gate")
            approve.click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        record = store.step(loop.session_id, 0)
        upcoming = loop.query_points[record.proposal.acquisition_index]  # step 1's q*, as the store says
        assert record.executed.q_star_index != record.proposal.acquisition_index  # a stale star would show

        def star_at(point: np.ndarray) -> bool:
            return handles.star.visible and np.allclose(handles.star.position[:2], point[:2], atol=1e-9)

        wait_until(lambda: loop.pending()[0] == "retraction", what="step 1's retraction gate")
        page.get_by_role("button", name="Pause").click()
        visible_text(page, "paused at the retraction proposal")
        wait_until(lambda: approve.is_disabled() and page.get_by_role("button", name="Skip").is_disabled(),
                   what="Approve and Skip disabled while paused")
        assert visible_count(page, "waiting for the operator's approval") == 0
        assert star_at(upcoming) and not handles.incision_candidates.visible  # step 0's candidates are gone
        wait_until(lambda: _camera_is_now(controller), what="the camera frame of the released tissue")
        page.get_by_role("button", name="EMERGENCY STOP").click()
        wait_until(lambda: loop.emergency_stopped, what="the emergency stop")
        visible_text(page, "EMERGENCY STOP - the arm is halted")
        wait_until(lambda: console.view is not None and console.view.emergency_stopped, what="the stopped view")
        assert star_at(upcoming) and not handles.incision_candidates.visible  # not step 0's executed star
        assert handles.lifted_outline.visible  # the plan the step will run again from
        wait_until(lambda: _camera_is_now(controller), what="the camera frame after the stop")
        page.get_by_role("button", name="Reset stop").click()
        wait_until(lambda: not loop.emergency_stopped and loop.paused, what="the reset (paused)")
        page.get_by_role("button", name="Resume").click()
        for gate in ("retraction", "incision"):
            wait_until(lambda: loop.pending()[0] == gate, what=f"step 1's {gate} gate, again")
            approve.click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 2 and loop.finished, what="the end of the run")
        visible_text(page, "finished after 2 steps")
        wait_until(lambda: not handles.star.visible, what="q* gone once the run is over")
        assert not handles.incision_candidates.visible and not handles.lifted_outline.visible
        assert store.step(loop.session_id, 1).proposal.acquisition_index is None  # the store: nothing next
        wait_until(lambda: _camera_is_now(controller), what="the camera frame at the end")


def test_a_refusal_goes_with_its_proposal_and_an_auto_skip_is_said(tmp_path, tiny_scene, untrained_ensemble,
                                                                   browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        page.get_by_label("Plane offset (mm)").fill("150")
        page.get_by_role("button", name="Apply plane").click()
        notice = visible_text(page, "does not lift q*")
        page.get_by_role("button", name="Approve").click()
        # Step 0's incision has no candidate here: skipped by the loop, then step 1's retraction is proposed.
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        incision = [d for d in store.step(loop.session_id, 0).decisions if d.gate == "incision"]
        assert [(d.kind, d.operator) for d in incision] == [("skip", NO_CANDIDATES)]
        visible_text(page, "Step 0 found no incision candidates")
        notice.wait_for(state="hidden", timeout=TIMEOUT_MS)  # the refusal went with step 0's proposal
        assert visible_count(page, "does not lift q*") == 0
        assert [d.kind for d in store.step(loop.session_id, 0).decisions if d.gate == "retraction"] == ["approve"]
