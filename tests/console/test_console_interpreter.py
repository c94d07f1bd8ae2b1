"""What an operator's command means to the loop (console/interpreter.py), without a loop or a browser."""

from __future__ import annotations

import math

import numpy as np

from bro_console.console import operator_commands as oc
from bro_console.console.interpreter import Refusal, to_loop
from bro_console.loop.gates import IncisionProposal
from bro_console.loop.shared_state import Decide, LoopSnapshot, Pause, ResetStop, SetAcquisition, SetMode


def _at_incision() -> LoopSnapshot:
    proposal = IncisionProposal(np.array([2, 5]), np.ones(8, dtype=bool))
    return LoopSnapshot(state="awaiting-incision", step_index=3, gate="incision", gate_id=9, revision=1,
                        proposal=proposal, planned=proposal)


def test_a_decision_names_the_proposal_and_the_operator_it_came_from():
    meant = to_loop(oc.Approve(4, 3, gate="incision", proposal_id=(9, 1), session="ops"), _at_incision())
    assert isinstance(meant, Decide)
    d = meant.decision
    assert (d.gate, d.kind, d.gate_id, d.revision, d.operator) == ("incision", "approve", 9, 1, "console:ops/tab4")
    plane = to_loop(oc.AdjustPlane(4, 3, angle_rad=math.pi / 2, offset_m=0.01, proposal_id=(9, 1)), _at_incision())
    assert isinstance(plane, Decide) and plane.decision.kind == "override"
    np.testing.assert_allclose(plane.decision.plane, (0.0, 1.0, 0.01), atol=1e-12)


def test_edit_clicks_toggle_a_cut_point_and_inspect_clicks_mean_nothing():
    add = to_loop(oc.PickQueryPoint(4, 3, index=7, gate="incision", edit=True, proposal_id=(9, 1)), _at_incision())
    drop = to_loop(oc.PickQueryPoint(4, 3, index=5, gate="incision", edit=True, proposal_id=(9, 1)), _at_incision())
    assert isinstance(add, Decide) and add.decision.incision_indices == (2, 5, 7)
    assert isinstance(drop, Decide) and drop.decision.incision_indices == (2,)
    assert to_loop(oc.PickQueryPoint(4, 3, index=7, gate="incision"), _at_incision()) is None


def test_commands_about_another_step_or_no_gate_are_refused_here():
    assert isinstance(to_loop(oc.Approve(4, 2, gate="incision", proposal_id=(8, 0)), _at_incision()), Refusal)
    idle = LoopSnapshot(step_index=3)
    assert to_loop(oc.Stop(4, 3), idle) == Refusal("stop takes effect at a gate: wait for the next proposal")
    stop = to_loop(oc.Stop(4, 3), _at_incision())
    assert isinstance(stop, Decide) and (stop.decision.gate, stop.decision.kind) == ("incision", "stop")
    bad = to_loop(oc.SetAcquisition(4, 3, name="nonsense"), idle)
    assert isinstance(bad, Refusal) and "nonsense" in bad.reason


def test_settings_and_run_commands_become_the_loops_own():
    idle = LoopSnapshot(step_index=0)
    assert to_loop(oc.Pause(1, 0), idle) == Pause()
    assert to_loop(oc.SetMode(1, 0, mode="autonomous"), idle) == SetMode("autonomous")
    assert to_loop(oc.SetAcquisition(1, 0, name="ucb"), idle) == SetAcquisition("ucb")
    assert to_loop(oc.ResetStop(1, 0), idle) == ResetStop()
