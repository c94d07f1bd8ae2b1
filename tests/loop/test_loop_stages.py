"""The sequencer's guarantees (issue 10): a fault after any stage leaves the loop state unchanged, and
operator commands from many threads are applied in order, by the loop thread only."""

from __future__ import annotations

import threading
from contextlib import contextmanager

import numpy as np
import pytest
from waits import wait_until

from bro_console.loop import stages
from bro_console.loop.commands import Pause, Resume, SetAcquisition
from bro_console.loop.gates import Decision
from bro_console.loop.settings import LoopSettings
from bro_console.loop.shared_state import Decide
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

STAGES = ("observe", "plan_trajectory", "classify", "update_map", "predict", "propose_incision", "incise",
          "measure", "propose_next")
BEFORE_INCISION = STAGES[:6]


def settings(**overrides):
    base = dict(max_steps=3, mc_samples=50, plane_samples=100, seed=11, confirm_empty_incisions=True)
    base.update(overrides)
    return LoopSettings(**base)


class InjectedFault(RuntimeError):
    pass


def _wait_for(loop, gate: str, timeout_s: float = 60.0) -> None:
    wait_until(lambda: loop.pending()[0] == gate, timeout_s, f"the {gate} gate")


@contextmanager
def _step_at_retraction_gate(loop):
    """Run one step on a loop thread of its own; yield it once the retraction gate is open; e-stop after."""
    runner = threading.Thread(target=loop.step, name="dissection-loop")
    runner.start()
    try:
        _wait_for(loop, "retraction")
        yield runner
    finally:
        loop.emergency_stop()
        runner.join(timeout=30)
        loop.events.close()


def _always_cut(original):
    """propose_incision that proposes at least one visible point, so the incise stage always runs."""
    def propose(query_points, posterior, visible, cut, rule):
        proposal = original(query_points, posterior, visible, cut, rule)
        if proposal.indices.size == 0:
            proposal = type(proposal)(np.flatnonzero(visible)[:1].astype(np.int64), visible)
        return proposal
    return propose


def _fail_after(original):
    def fail(*args, **kwargs):
        original(*args, **kwargs)
        raise InjectedFault("injected after the stage returned")
    return fail


@pytest.mark.parametrize("stage", STAGES)
def test_a_fault_after_any_stage_leaves_the_loop_state_unchanged(stage, monkeypatch, tmp_path, tiny_scene,
                                                                 untrained_ensemble):
    monkeypatch.setattr(stages, "propose_incision", _always_cut(stages.propose_incision))
    reference = simulated_loop(tiny_scene, 3, settings(), classifier=untrained_ensemble).step().record
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, settings(), store=store, classifier=untrained_ensemble)
    before = loop.committed
    sbhm_before = {k: np.copy(v) for k, v in before.sbhm.to_dict().items()}
    calls = {"n": 0}
    original = getattr(stages, stage)

    def counted(*args, **kwargs):
        calls["n"] += 1
        return _fail_after(original)(*args, **kwargs)

    monkeypatch.setattr(stages, stage, counted)
    outcome = loop.step()
    assert calls["n"] >= 1, f"the stage {stage} never ran"
    assert outcome.record is None and "InjectedFault" in outcome.reason
    assert loop.committed is before and loop.step_index == 0 and loop.state == "fault"
    for key, value in before.sbhm.to_dict().items():
        np.testing.assert_array_equal(value, sbhm_before[key])
    assert not loop.cut.any() and loop.next_retraction is before.next_retraction and loop.last_record is None
    assert store.session(loop.session_id).n_steps == 0
    assert loop.driver.last_motion() is None  # the tissue was released

    monkeypatch.setattr(stages, stage, original)
    again = loop.step()
    assert again.record is not None and again.record.index == 0 and store.session(loop.session_id).n_steps == 1
    if stage in BEFORE_INCISION:  # nothing in the world changed: the retried step is the uninterrupted one
        np.testing.assert_array_equal(again.record.mu_f, reference.mu_f)
        assert again.record.proposal.acquisition_index == reference.proposal.acquisition_index
    loop.events.close()


def test_a_failing_store_write_commits_nothing(monkeypatch, tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, settings(), store=store, classifier=untrained_ensemble)
    before = loop.committed
    monkeypatch.setattr(store, "append_step", _fail_after(lambda *a: None))
    outcome = loop.step()
    assert outcome.record is None and loop.committed is before and loop.state == "fault"
    loop.events.close()


def test_commands_from_many_threads_are_applied_in_order_by_the_loop_thread(tiny_scene, untrained_ensemble):
    loop = simulated_loop(tiny_scene, 3, settings(mode="supervised"), classifier=untrained_ensemble)
    with _step_at_retraction_gate(loop) as runner:
        _apply_from_many_threads(loop, runner)


def _apply_from_many_threads(loop, runner) -> None:
    n = len(loop.query_points)
    per_thread = {k: [int((7 * k + 3 * i) % n) for i in range(10)] for k in range(4)}
    futures: dict[int, list] = {k: [] for k in per_thread}
    start = threading.Barrier(len(per_thread) + 1)

    def operator(k: int) -> None:
        start.wait()
        for i, q_star in enumerate(per_thread[k]):
            futures[k].append(loop.put(Decide(Decision("retraction", "override", f"op{k}", q_star_index=q_star))))
            futures[k].append(loop.put(SetAcquisition("ucb" if i % 2 else "nei")))
            futures[k].append(loop.put(Pause() if i % 2 else Resume()))

    threads = [threading.Thread(target=operator, args=(k,)) for k in per_thread]
    for thread in threads:
        thread.start()
    start.wait()
    for thread in threads:
        thread.join()
    results = [f.result(timeout=30) for k in futures for f in futures[k]]
    assert all(r.accepted for r in results), [r.reason for r in results if not r.accepted]
    log = loop.command_log()
    assert len(log) == sum(len(f) for f in futures.values())
    assert [entry.sequence for entry in log] == sorted(entry.sequence for entry in log)  # FIFO
    assert {entry.thread_id for entry in log} == {runner.ident}  # only the loop thread applied them
    for k, q_stars in per_thread.items():
        applied = [e.command.decision.q_star_index for e in log
                   if isinstance(e.command, Decide) and e.command.decision.operator == f"op{k}"]
        assert applied == q_stars  # each operator's overrides in the order that operator sent them
    last_override = [e for e in log if isinstance(e.command, Decide)][-1].command.decision.q_star_index
    assert loop.pending()[1].q_star_index == last_override
    last_acquisition = [e for e in log if isinstance(e.command, SetAcquisition)][-1].command.name
    assert loop.acquisition == last_acquisition
    assert loop.paused == isinstance([e for e in log if isinstance(e.command, (Pause, Resume))][-1].command, Pause)


def test_a_decision_for_an_earlier_proposal_is_refused(tiny_scene, untrained_ensemble):
    loop = simulated_loop(tiny_scene, 3, settings(mode="supervised"), classifier=untrained_ensemble)
    with _step_at_retraction_gate(loop) as runner:
        shown = loop.snapshot().gate_id
        assert loop.submit(Decision("retraction", "approve", "surgeon", gate_id=shown)).accepted
        _wait_for(loop, "incision")
        stale = loop.submit(Decision("incision", "approve", "surgeon", gate_id=shown))  # a second, stale click
        assert not stale.accepted and f"proposal {shown}" in stale.reason
        assert loop.pending()[0] == "incision"  # still waiting for a decision about what is on screen


def test_the_loop_plans_with_its_plane_family(tiny_scene, untrained_ensemble):
    loop = simulated_loop(tiny_scene, 3, settings(), classifier=untrained_ensemble)
    centre = loop.tissue_centre
    np.testing.assert_allclose(centre, loop.driver.tissue_centre())
    planes = [loop.next_retraction.plane.as_tuple()]
    planes.append(tuple(loop.step().record.executed.plane))
    planes.append(loop.next_retraction.plane.as_tuple())
    for a, b, c in planes:  # the paper's planes: through the tissue centre
        assert abs(a * centre[0] + b * centre[1] - c) < 1e-12
    free = simulated_loop(tiny_scene, 3, settings(plane_family="free"), classifier=untrained_ensemble)
    assert abs(free.next_retraction.plane.signed_distance(centre[None])[0]) > 1e-6
    loop.events.close()
    free.events.close()


def test_a_mid_run_acquisition_change_is_recorded_and_honoured_on_resume(tmp_path, tiny_scene, untrained_ensemble):
    from bro_console.loop.simulation import resume_simulated_loop

    def run(path, interrupt):
        store = SessionStore(path)
        loop = simulated_loop(tiny_scene, 3, settings(max_steps=3), store=store, classifier=untrained_ensemble)
        first = loop.step().record
        loop.set_acquisition("ucb")  # queued; the loop thread applies it when the next step starts
        second = loop.step().record
        if interrupt:
            loop.events.close()
            store.close()
            store = SessionStore(path, create=False)
            loop = resume_simulated_loop(store, loop.session_id, classifier=untrained_ensemble)
            assert loop.acquisition == "ucb"
        third = loop.step().record
        loop.events.close()
        return first, second, third

    straight = run(tmp_path / "a.db", interrupt=False)
    resumed = run(tmp_path / "b.db", interrupt=True)
    assert [r.acquisition for r in straight] == ["ei", "ucb", "ucb"] == [r.acquisition for r in resumed]
    for a, b in zip(straight, resumed):
        np.testing.assert_array_equal(a.mu_f, b.mu_f)
        assert a.proposal.acquisition_index == b.proposal.acquisition_index


def test_an_incision_gate_without_candidates_needs_no_click(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, settings(mode="supervised", confirm_empty_incisions=False), store=store,
                          classifier=untrained_ensemble)
    with _step_at_retraction_gate(loop) as runner:
        assert loop.submit(Decision("retraction", "approve", "surgeon", gate_id=loop.snapshot().gate_id)).accepted
        runner.join(timeout=60)
        assert not runner.is_alive(), "the step waited at an incision gate with no candidate"
        record = store.step(loop.session_id, 0)
        assert record.proposal.incision_indices.size == 0  # the untrained ensemble proposes no cut
        incision = [d for d in record.decisions if d.gate == "incision"]
        assert [(d.kind, d.operator) for d in incision] == [("skip", "auto: no incision candidates")]
        assert record.executed_incision is None


def test_approve_while_paused_moves_nothing_and_reset_stop_rearms(tmp_path, tiny_scene, untrained_ensemble):
    from bro_console.loop.commands import ResetStop

    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, settings(mode="supervised"), store=store, classifier=untrained_ensemble)
    with _step_at_retraction_gate(loop) as runner:
        assert loop.pause().result(timeout=30).accepted
        refused = loop.submit(Decision("retraction", "approve", "surgeon"))
        assert not refused.accepted and "paused" in refused.reason
        assert loop.state == "awaiting-retraction" and loop.driver.last_motion() is None  # nothing moved
        loop.emergency_stop()
        runner.join(timeout=30)
        assert loop.emergency_stopped and store.session(loop.session_id).n_steps == 0
        # After the e-stop nothing runs until Reset stop, then Resume.
        holder = threading.Thread(target=loop.hold, name="dissection-loop")
        holder.start()
        assert loop.resume().result(timeout=30).accepted and loop.emergency_stopped
        assert loop.put(ResetStop()).result(timeout=30).accepted
        assert not loop.emergency_stopped and loop.paused and holder.is_alive()
        assert loop.resume().result(timeout=30).accepted
        holder.join(timeout=30)
        assert not holder.is_alive()  # the loop may run again


def test_a_resume_applied_as_the_hold_times_out_is_not_lost(tiny_scene, untrained_ensemble):
    """The runner holds in short slices (``hold(timeout_s=0.5)`` again and again). A Resume the loop thread
    applies in a slice's last pass must end the hold: once, the slice still answered "timed out", the next
    slice paused the loop anew and the operator's Resume was lost (the console showed Resume again)."""
    loop = simulated_loop(tiny_scene, 3, settings(mode="supervised"), classifier=untrained_ensemble)
    paused, resumed = loop.pause(), loop.resume()  # queued: the hold's first (and last) pass applies both
    answers: list[bool] = []
    holder = threading.Thread(target=lambda: answers.append(loop.hold(timeout_s=0.0)), name="dissection-loop")
    holder.start()
    holder.join(timeout=30)
    assert paused.result(timeout=1).accepted and resumed.result(timeout=1).accepted
    assert answers == [True] and not loop.paused  # resumed: the runner goes on to the step
    loop.events.close()


def test_a_stopped_loop_sleeps_while_it_waits_for_reset(tiny_scene, untrained_ensemble):
    """Held after an e-stop, the loop thread sleeps between commands: it services the queue a few times a
    second, not in a busy loop (a spinning stopped loop once took a core per console)."""
    loop = simulated_loop(tiny_scene, 3, settings(mode="supervised"), classifier=untrained_ensemble)
    loop.emergency_stop()
    before = loop.queue_services
    assert loop.hold(timeout_s=1.0) is False  # still stopped: the hold times out
    wakeups = loop.queue_services - before
    assert 1 <= wakeups <= 10, f"{wakeups} wake-ups in 1 s"
    loop.events.close()


def test_closing_the_console_stops_the_loop_and_ends_its_threads(tiny_scene, untrained_ensemble):
    from bro_console.console.app import Console
    from bro_console.console.controller import ConsoleController
    from bro_console.console.scene import SceneOptions
    from bro_console.loop.runner import LoopRunner

    loop = simulated_loop(tiny_scene, 3, settings(mode="supervised"), classifier=untrained_ensemble)
    console = Console(on_command=lambda c: None, port=0, print_url=False,
                      scene_options=SceneOptions(environment_map=None))
    controller = ConsoleController(LoopRunner(loop), console)
    before = set(threading.enumerate())
    controller.start()
    try:
        _wait_for(loop, "retraction")
        controller.close()  # the console goes away with the loop waiting at a gate
        assert loop.emergency_stopped and loop.driver.last_motion() is None  # nothing moved, arm halted
        assert not [t.name for t in set(threading.enumerate()) - before if t.is_alive()
                    and t.name in ("dissection-loop", "console-refresh", "console-animation")]
    finally:
        console.stop()
        loop.events.close()


def test_an_incision_the_driver_did_not_make_marks_nothing_cut():
    """A driver reporting the cut as not made (an operator's "not cut" on a dVRK, or a recording) leaves the
    cut mask empty and the outcome says so: the map's next steps do not treat the tissue as cut."""
    from bro_console.camera.frames import CameraIntrinsics, RGBDFrame
    from bro_console.loop.gates import IncisionProposal
    from bro_console.robot.recorded_driver import RecordedDriver

    k = CameraIntrinsics(8, 6, 10.0, 10.0, 4.0, 3.0)
    driver = RecordedDriver([RGBDFrame(np.ones((6, 8), np.float32), np.zeros((6, 8, 3), np.uint8), k, np.eye(4))])
    q = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.02, 0.0, 0.0]])
    outcome = stages.incise(driver, q, IncisionProposal(np.array([0, 2]), np.ones(3, bool)))
    assert not outcome.performed and not outcome.cut_now.any()
