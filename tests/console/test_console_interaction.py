"""Issue 12: every click means what the screen says, and the record says what the robot did.

Driven like an operator in Debian's headless Chromium (Playwright): buttons, dropdowns and typed numbers
in the real page. A click on the 3D scene is delivered through ``Console._pick``, the function viser's
scene-click callback calls (finding the pixel of one query point in a software-rendered canvas is not
what is under test). Every test asserts on what the robot did (the session store, the driver), not only
on the page.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_console_loop import TIMEOUT_MS, _operated, _wait

from bro_console.console import operator_commands as oc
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
    _wait(lambda: controller.console._panels[_tab(controller)].click_mode.value != "inspects a point",
          what="the edit mode")
    controller.console._pick(_tab(controller), index)
    _wait(lambda: controller.port.snapshot().proposal.q_star_index == index, what="the q* override")
    page.get_by_text("operator override").first.wait_for(timeout=TIMEOUT_MS)


def _pid(loop) -> tuple[int, int]:
    snap = loop.snapshot()
    return snap.gate_id, snap.revision


def test_inspect_changes_nothing_edit_mode_overrides_and_revert_restores(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        planned = loop.pending()[1]
        other = (planned.q_star_index + len(loop.query_points) // 2) % len(loop.query_points)
        controller.console._pick(_tab(controller), other)  # an inspect click (the default mode)
        page.get_by_text(f"query point #{other}").first.wait_for(timeout=TIMEOUT_MS)  # the inspector shows it
        time.sleep(1.0)
        assert loop.pending()[1] is planned  # ... and nothing else changed
        _move_q_star(page, controller, other)
        page.get_by_role("button", name="Revert to planner").click()
        _wait(lambda: loop.pending()[1].q_star_index == planned.q_star_index, what="the revert")
        page.get_by_text("planner's proposal").first.wait_for(timeout=TIMEOUT_MS)
        page.get_by_role("button", name="Approve").click()
        _wait(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        record = store.step(loop.session_id, 0)
        assert record.executed.q_star_index == record.planned.q_star_index == planned.q_star_index
        kinds = [d.kind for d in record.decisions if d.gate == "retraction"]
        assert kinds == ["override", "revert", "approve"]
        approve = [d for d in record.decisions if d.gate == "retraction" and d.kind == "approve"][0]
        assert approve.payload["gate_id"] == 1 and approve.payload["revision"] == 2  # the proposal id it named


def test_typed_offset_is_the_offset_executed(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        q = loop.query_points[loop.pending()[1].q_star_index, :2]
        angle_deg = round(math.degrees(math.atan2(q[1], q[0])), 1)
        normal = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
        offset_mm = float(math.floor(normal @ q * 1000.0 - 3.0))  # q* stays 3 mm inside the lifted side
        page.get_by_label("Plane angle (deg)").fill(f"{angle_deg}")  # planned once typing pauses
        _wait(lambda: abs(math.degrees(loop.pending()[1].plane.angle) - angle_deg) < 1e-9, what="the typed angle")
        field = page.get_by_label("Plane offset (mm)")
        _wait(lambda: abs(float(field.input_value()) - loop.pending()[1].plane.offset * 1000.0) < 0.06,
              what="the fields showing the new plan")
        field.click()
        field.press("Control+a")
        field.type(f"{offset_mm:.0f}", delay=50)  # key by key, like a person: no keystroke is a plan
        field.press("Enter")
        _wait(lambda: abs(loop.pending()[1].plane.offset - offset_mm / 1000.0) < 1e-12, what="the typed plane")
        planned_mm = {round(e.command.decision.plane[2] * 1000.0, 6) for e in loop.command_log()
                      if isinstance(e.command, Decide) and e.command.decision.plane is not None}
        typed = f"{offset_mm:.0f}"
        assert not planned_mm & {float(typed[:k]) for k in range(1, len(typed))}  # no keystroke was a plan
        pending = loop.pending()[1].plane
        assert pending.offset == pytest.approx(offset_mm / 1000.0, abs=1e-12)
        assert math.degrees(pending.angle) == pytest.approx(angle_deg, abs=1e-9)
        _wait(lambda: float(field.input_value()) == offset_mm, what="the field showing the planned value")
        page.get_by_role("button", name="Approve").click()
        _wait(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        a, b, c = store.step(loop.session_id, 0).executed.plane
        assert c == pytest.approx(offset_mm / 1000.0, abs=1e-12)  # executed exactly what was typed
        assert math.degrees(math.atan2(b, a)) == pytest.approx(angle_deg, abs=1e-9)


def test_a_plane_that_misses_q_star_is_refused_in_mm_and_the_refusal_stays(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        planned = loop.pending()[1]
        page.get_by_label("Plane offset (mm)").fill("150")
        page.get_by_role("button", name="Apply plane").click()
        notice = page.get_by_text("does not lift q*").first
        notice.wait_for(timeout=TIMEOUT_MS)
        assert "mm" in notice.inner_text() and "e-" not in notice.inner_text()
        time.sleep(3.0)
        assert notice.is_visible()  # it stays until dismissed or replaced
        page.get_by_role("button", name="Dismiss").click()
        notice.wait_for(state="hidden", timeout=TIMEOUT_MS)
        assert loop.pending()[1] is planned and store.session(loop.session_id).n_steps == 0


def test_autonomous_needs_confirmation_and_pause_blocks_approval(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(max_steps=2), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        _choose(page, "Mode", "autonomous")
        page.get_by_text("Switch to autonomous?").first.wait_for(timeout=TIMEOUT_MS)
        page.get_by_role("button", name="Stay supervised").click()
        time.sleep(2.0)
        assert loop.mode == "supervised" and store.session(loop.session_id).n_steps == 0  # nothing changed
        page.get_by_role("button", name="Pause").click()
        _wait(lambda: loop.paused, what="the pause")
        _wait(lambda: page.get_by_role("button", name="Approve").is_disabled(), what="Approve disabled while paused")
        controller.on_command(oc.Approve(_tab(controller), 0, gate="retraction", proposal_id=_pid(loop)))  # forged
        time.sleep(1.5)
        assert loop.pending()[0] == "retraction" and loop.driver.last_motion() is None  # nothing moved
        assert store.session(loop.session_id).n_steps == 0
        _choose(page, "Mode", "autonomous")
        page.get_by_role("button", name="Switch to autonomous").click()
        _wait(lambda: loop.mode == "autonomous", what="the confirmed switch")
        page.get_by_text("the robot executes proposals without approval").first.wait_for(timeout=TIMEOUT_MS)
        time.sleep(1.5)
        assert store.session(loop.session_id).n_steps == 0  # still paused: autonomous waits for Resume
        page.get_by_role("button", name="Resume").click()
        _wait(lambda: store.session(loop.session_id).n_steps == 2, what="the autonomous steps")


def test_after_e_stop_nothing_moves_until_reset_and_resume(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        page.get_by_role("button", name="EMERGENCY STOP").click()
        _wait(lambda: loop.emergency_stopped, what="the emergency stop")
        page.get_by_text("Reset stop (the arm lets go").first.wait_for(timeout=TIMEOUT_MS)
        assert page.get_by_role("button", name="Approve").is_disabled()
        controller.on_command(oc.Resume(_tab(controller), 0))  # Resume alone does nothing after an e-stop
        time.sleep(1.5)
        assert loop.emergency_stopped and loop.pending()[0] is None and loop.driver.last_motion() is None
        page.get_by_role("button", name="Reset stop").click()
        _wait(lambda: not loop.emergency_stopped and loop.paused, what="the reset (paused)")
        time.sleep(1.0)
        assert loop.pending()[0] is None and store.session(loop.session_id).n_steps == 0  # still nothing
        page.get_by_role("button", name="Resume").click()
        _wait(lambda: loop.pending()[0] == "retraction", what="the step running again")
        page.get_by_role("button", name="Approve").click()
        _wait(lambda: store.session(loop.session_id).n_steps == 1, what="the step after the reset")
        assert store.step(loop.session_id, 0).index == 0  # the interrupted step ran again as step 0


def test_during_the_motion_the_star_is_at_the_executed_q_star(tmp_path, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    scene = tmp_path / "slow_box.toml"  # the box preset with many load steps: a retraction slow enough to watch
    scene.write_text((Path(__file__).parents[2] / "scenes" / "box.toml").read_text().replace("load_steps = 10",
                                                                                             "load_steps = 60"))
    loop = simulated_loop(str(scene), 4, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        planned = loop.pending()[1]
        under = np.flatnonzero(loop.driver.world.scene.in_footprint(loop.query_points))
        target = int(under[len(under) // 3]) if int(under[len(under) // 3]) != planned.q_star_index else int(under[0])
        _move_q_star(page, controller, target)
        page.get_by_role("button", name="Approve").click()
        _wait(lambda: loop.state == "retracting", what="the motion")
        page.get_by_text("Executing").first.wait_for(timeout=TIMEOUT_MS)
        assert controller.live_view().acquisition_index == target, (loop.command_log(), planned.q_star_index)
        # From the approval to the release the star marks the executed q*, never the planner's.
        _wait(lambda: np.allclose(controller.console.scene.handles.star.position[:2], loop.query_points[target, :2],
                                  atol=1e-6), what="the star at the executed q*")
        while loop.snapshot().executing is not None:
            assert np.allclose(controller.console.scene.handles.star.position[:2], loop.query_points[target, :2],
                               atol=1e-6)
            time.sleep(0.05)
        _wait(lambda: store.session(loop.session_id).n_steps == 1 or loop.pending()[0] == "incision",
              what="the end of the motion", timeout_s=180)


def test_an_approve_made_on_gate_a_never_approves_gate_b(tmp_path, tiny_scene, untrained_ensemble):
    """A slow server: the operator's Approve for the retraction is handled only after the incision gate
    opened. It names the retraction's proposal id, so it is refused, and the incision stays pending."""
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, _settings(confirm_empty_incisions=True), store=store,
                          classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        shown = _pid(loop)
        tab = _tab(controller)
        page.get_by_role("button", name="Approve").click()  # the first click: approves the retraction
        _wait(lambda: loop.pending()[0] == "incision", what="the incision gate")
        late = threading.Thread(target=controller.on_command,  # the second click, handled late
                                args=(oc.Approve(tab, 0, gate="retraction", proposal_id=shown),))
        late.start()
        late.join(timeout=30)
        stale_incision = threading.Thread(target=controller.on_command,
                                          args=(oc.Approve(tab, 0, gate="incision", proposal_id=shown),))
        stale_incision.start()
        stale_incision.join(timeout=30)
        time.sleep(1.0)
        assert loop.pending()[0] == "incision"  # B was not approved by A's clicks
        assert store.session(loop.session_id).n_steps == 0
        page.get_by_text("proposal").first.wait_for(timeout=TIMEOUT_MS)
        page.get_by_role("button", name="Approve").click()  # B approved by a click made on B
        _wait(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
        incision = [d for d in store.step(loop.session_id, 0).decisions if d.gate == "incision"]
        assert [d.kind for d in incision] == ["approve"] and incision[0].payload["gate_id"] == shown[0] + 1


def test_sessions_show_json_lists_what_the_operator_saw_decided_and_the_robot_did(tmp_path, tiny_scene,
                                                                                  untrained_ensemble, capsys):
    import json

    from bro_console.cli import main

    path = tmp_path / "s.db"
    store = SessionStore(path)
    loop = simulated_loop(tiny_scene, 3, _settings(), store=store, classifier=untrained_ensemble)
    with _operated(loop, store) as (page, controller):
        _wait(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        planned = loop.pending()[1]
        other = (planned.q_star_index + 7) % len(loop.query_points)
        _move_q_star(page, controller, other)
        page.get_by_role("button", name="Approve").click()
        _wait(lambda: store.session(loop.session_id).n_steps == 1, what="step 0 in the store")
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
