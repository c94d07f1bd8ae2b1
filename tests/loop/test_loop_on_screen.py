"""Issue 22 on the loop side: a decision is taken only from a tab that showed the live proposal long enough
(:class:`~bro_console.loop.gates.OnScreen`), every refusal is in the audit trail, Skip is refused while paused,
and each decision is stored with the time it was applied and sent."""

from __future__ import annotations

import time

import pytest
from loop_thread import one_step_on_a_thread
from waits import wait_until

from bro_console.loop.gates import Decision, OnScreen
from bro_console.loop.settings import LoopSettings
from bro_console.loop.shared_state import Decide
from bro_console.loop.simulation import simulated_loop
from bro_console.records import OperatorDecision
from bro_console.store import SessionStore

SHOWN = (1, 0)


def _decision(kind: str = "approve", shown: OnScreen | None = None, **named: int) -> Decision:
    return Decision("retraction", kind, "console:op/tab3", gate_id=named.get("gate_id", SHOWN[0]),
                    revision=named.get("revision", SHOWN[1]), on_screen=shown)


def test_on_screen_refuses_a_stored_step_another_proposal_and_a_decision_sent_too_early() -> None:
    live = OnScreen(SHOWN, None, 1.2, 1.0)
    assert live.refusal(_decision()) == ""
    assert "stored step 2" in OnScreen(SHOWN, 2, 5.0, 1.0).refusal(_decision())
    assert "did not show that proposal" in OnScreen(None, None, 0.0, 1.0).refusal(_decision())
    assert "did not show that proposal" in live.refusal(_decision(revision=1))
    early = OnScreen(SHOWN, None, 0.3, 1.0).refusal(_decision("skip"))
    assert early == "this proposal has been on screen 0.3 s; decisions need 1.0 s"
    assert OnScreen(SHOWN, None, 0.3, 1.0).refusal(_decision("override")) == ""  # an edit needs no dwell
    assert _decision(shown=OnScreen(SHOWN, None, 1.23456, 1.0)).payload()["on_screen_s"] == 1.235


def test_a_decision_file_written_before_sent_s_reads_as_it_was() -> None:
    old = {"gate": "retraction", "kind": "approve", "operator": "console:3", "payload": {}, "time_s": 12.5}
    decision = OperatorDecision(**old)
    assert decision.sent_s is None and decision.to_json() == old  # and is written back unchanged
    new = OperatorDecision("retraction", "approve", "console:3", {}, time_s=12.5, sent_s=12.25)
    assert OperatorDecision(**new.to_json()) == new


@pytest.fixture
def gated_loop(tmp_path, tiny_scene, untrained_ensemble):
    """A supervised loop running one step on a thread of its own, with its store."""
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    with one_step_on_a_thread(loop) as worker:
        yield loop, store, worker


def test_refused_decisions_are_audited_and_leave_no_decision_in_the_store(gated_loop):
    loop, store, worker = gated_loop
    wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
    snap = loop.snapshot()
    shown = (snap.gate_id, snap.revision)
    named = dict(gate_id=shown[0], revision=shown[1])
    refused = [(OnScreen(shown, 0, 4.0, 1.0), "shows stored step 0"),
               (OnScreen(shown, None, 0.3, 1.0), "on screen 0.3 s; decisions need 1.0 s"),
               (OnScreen(None, None, 0.0, 1.0), "did not show that proposal")]
    for on_screen, why in refused:
        result = loop.submit(_decision("approve", on_screen, **named))
        assert not result.accepted and why in result.reason, result.reason
    loop.pause().result(timeout=30)
    result = loop.submit(_decision("skip", OnScreen(shown, None, 4.0, 1.0), **named))
    assert not result.accepted and "paused" in result.reason and "skipping" in result.reason
    audit = [e for e in loop.command_log() if isinstance(e.command, Decide)]
    assert len(audit) == 4 and not any(e.result.accepted for e in audit)
    assert [e.command.decision.on_screen.stored_step for e in audit[:1]] == [0]  # what the tab showed, kept
    assert loop.pending()[0] == "retraction" and store.session(loop.session_id).n_steps == 0
    loop.resume().result(timeout=30)
    assert loop.submit(_decision("approve", OnScreen(shown, None, 1.5, 1.0), **named)).accepted
    worker.join(timeout=120)
    record = store.step(loop.session_id, 0)
    approve = record.decisions[0]
    assert (approve.kind, approve.payload["on_screen_s"]) == ("approve", 1.5)
    assert len(record.decisions) == 2  # the approval and the incision's, nothing of the refused four


def test_each_override_and_revert_is_stored_at_the_time_it_was_applied(gated_loop):
    loop, store, worker = gated_loop
    wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
    gate_id = loop.snapshot().gate_id
    n = len(loop.query_points)
    applied: list[tuple[float, float]] = []  # (before sending, after the answer), per decision
    for revision, decision in enumerate([
            Decision("retraction", "override", "t", q_star_index=(loop.pending()[1].q_star_index + n // 2) % n),
            Decision("retraction", "revert", "t"), Decision("retraction", "approve", "t")]):
        before = time.time()
        assert loop.submit(Decision(decision.gate, decision.kind, decision.operator,
                                    q_star_index=decision.q_star_index, gate_id=gate_id,
                                    revision=revision)).accepted
        applied.append((before, time.time()))
    worker.join(timeout=120)
    stored = [d for d in store.step(loop.session_id, 0).decisions if d.gate == "retraction"]
    assert [d.kind for d in stored] == ["override", "revert", "approve"]
    for decision, (before, after) in zip(stored, applied):
        assert before <= decision.sent_s <= decision.time_s <= after, (decision, before, after)
    assert stored[0].time_s < stored[1].time_s < stored[2].time_s  # each its own time, not the gate's last
