"""The cut gate on an arm that cannot cut (an OperatorCuts driver), without ROS: the simulator's arm made
to hand every approved incision to the operator, as the dVRK does."""

from __future__ import annotations

import numpy as np
import pytest
from loop_thread import one_step_on_a_thread
from waits import wait_until

from bro_console.loop import stages
from bro_console.loop.composition import LoopParts, build_loop
from bro_console.loop.gates import CutRequest, Decision
from bro_console.loop.settings import LoopSettings
from bro_console.records import SessionInfo
from bro_console.robot.driver import DriverFault, IncisionReport, OperatorCuts
from bro_console.robot.sim_driver import SimDriver
from bro_console.sim.config import load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.store import SessionStore


class HandCutSimDriver(SimDriver):
    """The simulator's arm that, like the dVRK, never cuts: the operator does, and says so."""

    def execute_incision(self, points: np.ndarray) -> IncisionReport:
        raise DriverFault("this arm cannot cut")

    def operator_incision(self, points: np.ndarray, performed: bool, seconds: float) -> IncisionReport:
        return IncisionReport(np.asarray(points), performed, "operator", "", seconds)


def _wait_for(loop, gate: str) -> None:
    wait_until(lambda: loop.pending()[0] == gate, timeout_s=60.0, what=f"the {gate} gate to open")


@pytest.fixture
def hand_cut_loop(tmp_path, tiny_scene, untrained_ensemble, monkeypatch):
    """An autonomous loop on HandCutSimDriver whose incision gate always proposes a visible point."""
    original = stages.propose_incision

    def propose(query_points, posterior, visible, cut, rule):
        proposal = original(query_points, posterior, visible, cut, rule)
        if proposal.indices.size == 0:
            proposal = type(proposal)(np.flatnonzero(visible & ~cut)[:1].astype(np.int64), visible)
        return proposal

    monkeypatch.setattr(stages, "propose_incision", propose)
    sim = SimulatedDissection.sample(load_scene_config(tiny_scene), 3)
    store = SessionStore(tmp_path / "s.db")
    info = SessionInfo(scene="tiny", settings={}, seed=1, robot_backend="hand-cut")
    settings = LoopSettings(mode="autonomous", max_steps=2, mc_samples=50, plane_samples=100, seed=11)
    loop = build_loop(LoopParts(HandCutSimDriver(sim), sim.query_points, info), settings, store=store,
                      classifier=untrained_ensemble)
    assert isinstance(loop.driver, OperatorCuts)
    with one_step_on_a_thread(loop) as worker:
        yield loop, store, worker


def test_the_cut_gate_waits_even_in_autonomous_mode_and_takes_only_a_named_answer(hand_cut_loop):
    loop, store, worker = hand_cut_loop
    _wait_for(loop, "cut")  # retraction and incision approved themselves (autonomous); the cut did not
    passes = loop.queue_services  # the loop looks at its queue (and at the mode) a few times a second
    wait_until(lambda: loop.queue_services >= passes + 3, what="three passes of the loop at the cut gate")
    snap = loop.snapshot()
    assert snap.gate == "cut" and isinstance(snap.proposal, CutRequest) and store.session(loop.session_id).n_steps == 0
    named = dict(gate_id=snap.gate_id, revision=snap.revision)
    for refused, why in ((Decision("cut", "approve", "t"), "must name the proposal"),
                         (Decision("cut", "approve", "t", gate_id=snap.gate_id - 1, revision=0), "was for proposal"),
                         (Decision("incision", "approve", "t", **named), "not a incision"),
                         (Decision("cut", "override", "t", incision_indices=(0,), **named), "takes only"),
                         (Decision("cut", "stop", "t", **named), "takes only")):
        result = loop.submit(refused)
        assert not result.accepted and why in result.reason, (refused, result.reason)
    assert loop.pending()[0] == "cut"
    assert loop.submit(Decision("cut", "skip", "tab 7", **named)).accepted  # "not cut"
    worker.join(timeout=60)
    record = store.step(loop.session_id, 0)
    confirmation = record.decisions[-1]
    assert (confirmation.gate, confirmation.kind, confirmation.operator) == ("cut", "skip", "tab 7")
    assert confirmation.payload["gate_id"] == snap.gate_id and confirmation.payload["performed"] is False
    assert confirmation.payload["incision_indices"] == [int(i) for i in snap.proposal.indices]
    assert record.executed_incision is None and not record.cut.any()  # "not cut" marks nothing cut


def test_an_emergency_stop_at_the_cut_gate_commits_nothing(hand_cut_loop):
    loop, store, worker = hand_cut_loop
    _wait_for(loop, "cut")
    loop.emergency_stop()
    worker.join(timeout=30)
    assert not worker.is_alive() and loop.step_index == 0 and store.session(loop.session_id).n_steps == 0
    assert loop.pending() == (None, None)
