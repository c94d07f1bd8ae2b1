"""Issue 12: every click means what the screen says, and the record says what the robot did.

Driven like an operator in Debian's headless Chromium (Playwright): buttons, dropdowns and typed numbers
in the real page. A click on the 3D scene is delivered through ``Console.pick``, the function viser's
scene-click callback calls (finding the pixel of one query point in a software-rendered canvas is not
what is under test). Every test asserts on what the robot did (the session store, the driver), not only
on the page.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from test_console_loop import TIMEOUT_MS, _caught_up, _loop_with_a_slow_arm, _operated, _pid
from waits import visible_text, wait_until

from bro_console.console.wording import point_words
from bro_console.loop import commands as oc
from bro_console.loop.commands import ResetStop, Resume, SetMode
from bro_console.loop.settings import LoopSettings
from bro_console.loop.shared_state import Decide
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

pytest.importorskip("playwright")


def _settings(**overrides) -> LoopSettings:
    base = dict(mode="supervised", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    base.update(overrides)
    return LoopSettings(**base)


def _tab(controller) -> int:
    (tab,) = controller.console.gate.operator_ids
    return tab


def _choose(page, label: str, option: str) -> None:
    """Pick ``option`` in the viser dropdown labelled ``label``, as a person does (open it, click the option)."""
    page.get_by_role("combobox", name=label).click()
    page.get_by_role("option", name=option).click()


def _move_q_star(page, controller, index: int) -> None:
    """In the "moves q*" edit mode, click query point ``index``; wait until the override is shown."""
    _choose(page, "Clicking the tissue", "moves q* (retraction)")
    wait_until(lambda: controller.console.operator_panel(_tab(controller)).click_mode.value != "inspects a point",
               what="the edit mode")
    controller.console.pick(_tab(controller), index)
    wait_until(lambda: controller.port.snapshot().proposal.q_star_index == index, what="the q* override")
    visible_text(page, "operator override")


def _serviced(loop) -> None:
    """Wait until the paused loop thread has applied every command queued so far (a Pause changes nothing
    then; its future is answered when the loop thread takes it, after everything queued before it)."""
    assert loop.paused
    loop.pause().result(timeout=60)


def _applied(loop, kind: type) -> None:
    """Wait until the loop thread has applied a command of ``kind`` (it is in the audit trail)."""
    wait_until(lambda: any(isinstance(e.command, kind) for e in loop.command_log()),
               what=f"the loop thread to apply {kind.__name__}")


def _redrawn_keeps(page, controller, notice) -> None:
    """Redraw every panel of the live view (as any new loop state does); once the page has applied it,
    ``notice`` is still visible."""
    controller.refresh()
    _caught_up(page, controller.console, _tab(controller))
    assert notice.is_visible()


def test_inspect_changes_nothing_edit_mode_overrides_and_revert_restores(tmp_path, tiny_scene, untrained_ensemble,
                                                                         browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        planned = loop.pending()[1]
        other = (planned.q_star_index + len(loop.query_points) // 2) % len(loop.query_points)
        applied = len(loop.command_log())
        controller.console.pick(_tab(controller), other)  # an inspect click (the default mode), handled here
        visible_text(page, point_words(loop.query_points[other]))  # the inspector shows it
        assert loop.pending()[1] is planned and len(loop.command_log()) == applied  # ... and nothing else changed
        _move_q_star(page, controller, other)
        page.get_by_role("button", name="Revert to planner").click()
        wait_until(lambda: loop.pending()[1].q_star_index == planned.q_star_index, what="the revert")
        visible_text(page, "planner's proposal")
        page.get_by_role("button", name="Approve").click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        record = store.step(loop.session_id, 0)
        assert record.executed.q_star_index == record.planned.q_star_index == planned.q_star_index
        kinds = [d.kind for d in record.decisions if d.gate == "retraction"]
        assert kinds == ["override", "revert", "approve"]
        approve = [d for d in record.decisions if d.gate == "retraction" and d.kind == "approve"][0]
        assert approve.payload["gate_id"] == 1 and approve.payload["revision"] == 2  # the proposal id it named


def test_typed_offset_is_the_offset_executed(tmp_path, tiny_scene, untrained_ensemble, browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        q = loop.query_points[loop.pending()[1].q_star_index, :2]
        angle_deg = round(math.degrees(math.atan2(q[1], q[0])), 1)
        normal = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
        offset_mm = float(math.floor(normal @ q * 1000.0 - 3.0))  # q* stays 3 mm inside the lifted side
        page.get_by_label("Plane angle (deg)").fill(f"{angle_deg}")  # planned once typing pauses
        wait_until(lambda: abs(math.degrees(loop.pending()[1].plane.angle) - angle_deg) < 1e-9, what="the typed angle")
        field = page.get_by_label("Plane offset (mm)")
        visible_text(page, "operator override")  # the panel redrawn for the new plan (its fields first)
        assert abs(float(field.input_value()) - loop.pending()[1].plane.offset * 1000.0) < 0.06
        field.click()
        field.press("Control+a")
        field.type(f"{offset_mm:.0f}", delay=50)  # key by key, like a person: no keystroke is a plan
        field.press("Enter")
        wait_until(lambda: abs(loop.pending()[1].plane.offset - offset_mm / 1000.0) < 1e-12, what="the typed plane")
        planned_mm = {round(e.command.decision.plane[2] * 1000.0, 6) for e in loop.command_log()
                      if isinstance(e.command, Decide) and e.command.decision.plane is not None}
        typed = f"{offset_mm:.0f}"
        assert not planned_mm & {float(typed[:k]) for k in range(1, len(typed))}  # no keystroke was a plan
        pending = loop.pending()[1].plane
        assert pending.offset == pytest.approx(offset_mm / 1000.0, abs=1e-12)
        assert math.degrees(pending.angle) == pytest.approx(angle_deg, abs=1e-9)
        wait_until(lambda: float(field.input_value()) == offset_mm, what="the field showing the planned value")
        # The field holds what was typed even before the panel is redrawn for the new revision: wait for the
        # tab's panel to show it (an Approve of the previous revision is refused as stale, rightly).
        wait_until(lambda: controller.console.on_screen(_tab(controller)).proposal_id == _pid(loop),
                   what="the tab's panel showing the typed plane's revision")
        page.get_by_role("button", name="Approve").click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        a, b, c = store.step(loop.session_id, 0).executed.plane
        assert c == pytest.approx(offset_mm / 1000.0, abs=1e-12)  # executed exactly what was typed
        assert math.degrees(math.atan2(b, a)) == pytest.approx(angle_deg, abs=1e-9)


def test_a_plane_that_misses_q_star_is_refused_in_mm_and_the_refusal_stays(tmp_path, tiny_scene, untrained_ensemble,
                                                                           browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        planned = loop.pending()[1]
        page.get_by_label("Plane offset (mm)").fill("150")
        page.get_by_role("button", name="Apply plane").click()
        notice = visible_text(page, "does not lift q*")
        assert "mm" in notice.inner_text() and "e-" not in notice.inner_text()
        _redrawn_keeps(page, controller, notice)  # it stays until dismissed or replaced
        page.get_by_role("button", name="Dismiss").click()
        notice.wait_for(state="hidden", timeout=TIMEOUT_MS)
        assert loop.pending()[1] is planned and store.session(loop.session_id).n_steps == 0


def test_autonomous_needs_confirmation_and_pause_blocks_approval(tmp_path, tiny_scene, untrained_ensemble, browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(max_steps=2), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        _choose(page, "Mode", "autonomous")
        question = visible_text(page, "Switch to autonomous?")
        page.get_by_role("button", name="Stay supervised").click()
        question.wait_for(state="hidden", timeout=TIMEOUT_MS)
        page.get_by_role("button", name="Pause").click()  # sent after the choice: applied after anything it sent
        wait_until(lambda: loop.paused, what="the pause")
        assert loop.mode == "supervised" and store.session(loop.session_id).n_steps == 0  # nothing changed
        assert not any(isinstance(e.command, SetMode) for e in loop.command_log())
        wait_until(lambda: page.get_by_role("button", name="Approve").is_disabled(), what="Approve disabled while paused")
        controller.on_command(oc.Approve(client_id=_tab(controller), step=0, gate="retraction",  # forged
                                         proposal_id=_pid(loop)))
        _serviced(loop)  # (on_command waited for the loop's answer; this also lets a motion it started show)
        assert not any(e.result.accepted for e in loop.command_log() if isinstance(e.command, Decide))
        assert loop.pending()[0] == "retraction" and loop.driver.last_motion() is None  # nothing moved
        assert store.session(loop.session_id).n_steps == 0
        _choose(page, "Mode", "autonomous")
        page.get_by_role("button", name="Switch to autonomous").click()
        wait_until(lambda: loop.mode == "autonomous", what="the confirmed switch")
        visible_text(page, "the robot executes proposals without approval")
        _serviced(loop)
        assert loop.pending()[0] == "retraction" and loop.driver.last_motion() is None  # autonomous waits for Resume
        assert store.session(loop.session_id).n_steps == 0
        page.get_by_role("button", name="Resume").click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 2, what="the autonomous steps")


def test_after_e_stop_nothing_moves_until_reset_and_resume(tmp_path, tiny_scene, untrained_ensemble, browser):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        page.get_by_role("button", name="EMERGENCY STOP").click()
        wait_until(lambda: loop.emergency_stopped, what="the emergency stop")
        visible_text(page, "Reset stop (the arm lets go")
        assert page.get_by_role("button", name="Approve").is_disabled()
        controller.on_command(oc.Resume(client_id=_tab(controller), step=0))  # Resume alone does nothing after an e-stop
        _applied(loop, Resume)
        assert loop.emergency_stopped and loop.pending()[0] is None and loop.driver.last_motion() is None
        page.get_by_role("button", name="Reset stop").click()
        wait_until(lambda: not loop.emergency_stopped and loop.paused, what="the reset (paused)")
        _applied(loop, ResetStop)
        _serviced(loop)
        assert loop.pending()[0] is None and store.session(loop.session_id).n_steps == 0  # still nothing
        page.get_by_role("button", name="Resume").click()
        wait_until(lambda: loop.pending()[0] == "retraction", what="the step running again")
        page.get_by_role("button", name="Approve").click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="the step after the reset")
        assert store.step(loop.session_id, 0).index == 0  # the interrupted step ran again as step 0


def test_during_the_motion_the_star_is_at_the_executed_q_star(tmp_path, untrained_ensemble, browser):
    """The box scene, the arm held still after the first load step until the star has been seen at the
    executed q* (a retraction slow enough to watch on any machine), then checked at every poll to the release."""
    store = SessionStore(tmp_path / "s.db")
    go_on = threading.Event()
    loop = _loop_with_a_slow_arm("box", 4, _settings(), store, untrained_ensemble, from_retraction=1,
                                 released=go_on.is_set)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        planned = loop.pending()[1]
        under = np.flatnonzero(loop.driver.world.scene.in_footprint(loop.query_points))
        target = int(under[len(under) // 3]) if int(under[len(under) // 3]) != planned.q_star_index else int(under[0])
        _move_q_star(page, controller, target)
        page.get_by_role("button", name="Approve").click()
        try:
            assert loop.driver.waiting_mid_motion.wait(90), "the arm never reached its first load step"
            assert loop.state == "retracting"
            visible_text(page, "Executing")
            assert controller.live_view().acquisition_index == target, (loop.command_log(), planned.q_star_index)
            # From the approval to the release the star marks the executed q*, never the planner's.
            wait_until(lambda: np.allclose(controller.console.scene.handles.star.position[:2],
                                           loop.query_points[target, :2], atol=1e-6), what="the star at the executed q*")
        finally:
            go_on.set()

        def released() -> bool:
            assert np.allclose(controller.console.scene.handles.star.position[:2], loop.query_points[target, :2],
                               atol=1e-6)
            return loop.snapshot().executing is None

        wait_until(released, 180, "the release (the star checked at every poll until then)")
        wait_until(lambda: store.session(loop.session_id).n_steps == 1 or loop.pending()[0] == "incision",
              what="the end of the motion", timeout_s=180)


def test_an_approve_made_on_gate_a_never_approves_gate_b(tmp_path, tiny_scene, untrained_ensemble, browser):
    """A slow server: the operator's Approve for the retraction is handled only after the incision gate
    opened. It names the retraction's proposal id, so it is refused, and the incision stays pending."""
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(confirm_empty_incisions=True), store=store,
                          classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        shown = _pid(loop)
        tab = _tab(controller)
        page.get_by_role("button", name="Approve").click()  # the first click: approves the retraction
        wait_until(lambda: loop.pending()[0] == "incision", what="the incision gate")
        late = threading.Thread(target=controller.on_command,  # the second click, handled late
                                args=(oc.Approve(client_id=tab, step=0, gate="retraction", proposal_id=shown),))
        late.start()
        late.join(timeout=30)
        stale_incision = threading.Thread(target=controller.on_command,
                                          args=(oc.Approve(client_id=tab, step=0, gate="incision", proposal_id=shown),))
        stale_incision.start()
        stale_incision.join(timeout=30)
        assert not late.is_alive() and not stale_incision.is_alive()  # each waited for the loop's answer
        assert loop.pending()[0] == "incision"  # B was not approved by A's clicks
        assert store.session(loop.session_id).n_steps == 0
        visible_text(page, "proposal")
        page.get_by_role("button", name="Approve").click()  # B approved by a click made on B
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        incision = [d for d in store.step(loop.session_id, 0).decisions if d.gate == "incision"]
        assert [d.kind for d in incision] == ["approve"] and incision[0].payload["gate_id"] == shown[0] + 1


def test_sessions_show_json_lists_what_the_operator_saw_decided_and_the_robot_did(tmp_path, tiny_scene,
                                                                                  untrained_ensemble, capsys, browser):
    import json

    from bro_console.cli import main

    path = tmp_path / "s.db"
    store = SessionStore(path)
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store, browser) as (page, controller):
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        planned = loop.pending()[1]
        other = (planned.q_star_index + 7) % len(loop.query_points)
        _move_q_star(page, controller, other)
        page.get_by_role("button", name="Approve").click()
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
    capsys.readouterr()  # drop what the console printed
    assert main(["sessions", "show", str(path), str(loop.session_id), "--json"]) == 0
    (step,) = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["steps"]
    assert step["planned_retraction"]["q_star"] == planned.q_star_index  # what the operator was shown
    assert step["executed_retraction"]["q_star"] == other and isinstance(step["executed_retraction"]["performed"], bool)
    log = step["decision_log"]
    assert [(d["gate"], d["kind"]) for d in log] == [("retraction", "override"), ("retraction", "approve"),
                                                     ("incision", "skip")]
    override, approve = log[0], log[1]
    assert override["operator"].startswith("console:") and override["payload"]["q_star_index"] == other
    assert approve["payload"]["q_star_index"] == other and approve["payload"]["revision"] == 1  # the id it saw
    assert log[2]["operator"] == "auto: no incision candidates" and step["executed_incision"] is None
