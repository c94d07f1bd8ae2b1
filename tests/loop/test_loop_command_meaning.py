"""What a command means to the loop (loop/command_meaning.py), without a loop thread or a browser; and the
port's one entry point, ``LoopRunner.send``, on a loop that is not running."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from bro_console.loop import commands as oc
from bro_console.loop.command_meaning import Accepted, Refusal, to_loop
from bro_console.loop.gates import IncisionProposal
from bro_console.loop.shared_state import Decide, LoopSnapshot


def _at_incision() -> LoopSnapshot:
    proposal = IncisionProposal(np.array([2, 5]), np.ones(8, dtype=bool))
    return LoopSnapshot(state="awaiting-incision", step_index=3, gate="incision", gate_id=9, revision=1,
                        proposal=proposal, planned=proposal)


def test_a_decision_names_the_proposal_and_the_operator_it_came_from():
    meant = to_loop(oc.Approve(client_id=4, step=3, gate="incision", proposal_id=(9, 1), session="ops"),
                    _at_incision())
    assert isinstance(meant, Decide)
    d = meant.decision
    assert (d.gate, d.kind, d.gate_id, d.revision, d.operator) == ("incision", "approve", 9, 1, "console:ops/tab4")
    plane = to_loop(oc.AdjustPlane(client_id=4, step=3, angle_rad=math.pi / 2, offset_m=0.01, proposal_id=(9, 1)),
                    _at_incision())
    assert isinstance(plane, Decide) and plane.decision.kind == "override"
    np.testing.assert_allclose(plane.decision.plane, (0.0, 1.0, 0.01), atol=1e-12)


def test_edit_clicks_toggle_a_cut_point_and_inspect_clicks_mean_nothing():
    def pick(index: int, **edit) -> Decide | None:
        meant = to_loop(oc.PickQueryPoint(client_id=4, step=3, index=index, gate="incision", **edit), _at_incision())
        assert not isinstance(meant, Refusal)
        return meant

    add, drop = pick(7, edit=True, proposal_id=(9, 1)), pick(5, edit=True, proposal_id=(9, 1))
    assert isinstance(add, Decide) and add.decision.incision_indices == (2, 5, 7)
    assert isinstance(drop, Decide) and drop.decision.incision_indices == (2,)
    assert pick(7) is None


def test_commands_about_another_step_or_no_gate_are_refused_here():
    stale = oc.Approve(client_id=4, step=2, gate="incision", proposal_id=(8, 0))
    assert to_loop(stale, _at_incision()) == Refusal("that was step 2; step 3 is pending now")
    idle = LoopSnapshot(step_index=3)
    assert to_loop(oc.Stop(client_id=4, step=3), idle) == Refusal("stop takes effect at a gate: wait for the next "
                                                                  "proposal")
    stop = to_loop(oc.Stop(client_id=4, step=3), _at_incision())
    assert isinstance(stop, Decide) and (stop.decision.gate, stop.decision.kind) == ("incision", "stop")
    bad = to_loop(oc.SetAcquisition(client_id=4, step=3, name="nonsense"), idle)
    assert isinstance(bad, Refusal) and "nonsense" in bad.reason


def test_settings_and_run_commands_are_queued_as_they_are():
    """One vocabulary: the loop's queue takes the command the browser sent (its audit trail names the tab)."""
    idle = LoopSnapshot(step_index=0)
    for command in (oc.Pause(client_id=1, step=0), oc.Resume(client_id=1, step=0),
                    oc.SetMode(client_id=1, step=0, mode="autonomous"),
                    oc.SetAcquisition(client_id=1, step=0, name="ucb"), oc.ResetStop(client_id=1, step=0)):
        assert to_loop(command, idle) is command
    assert to_loop(oc.ShowStep(client_id=1, step=2, target_step=0), idle) is None  # display only
    assert to_loop(oc.EmergencyStop(client_id=1, step=0), _at_incision()) is None  # never queued (send stops)


def test_a_command_from_no_console_needs_no_tab_and_no_step():
    """``loop.put(Pause())``, a script, a test: the defaults name no tab and no step; who sent it reads so."""
    assert oc.Pause() == oc.Pause(client_id=oc.NO_TAB, step=oc.NO_STEP, session="")
    assert oc.Pause().operator == "headless" and oc.Pause(session="cli").operator == "headless:cli"
    assert oc.SetMode("supervised").mode == "supervised" and oc.SetAcquisition("ucb").name == "ucb"
    # The console's own strings are unchanged: a tab, or the E-STOP endpoint (which knows no tab).
    assert oc.Pause(client_id=3, step=0, session="ops").operator == "console:ops/tab3"
    assert oc.EmergencyStop(client_id=oc.ESTOP_ENDPOINT, step=0, session="ops").operator == "console:ops/estop-endpoint"
    assert oc.Pause(client_id=3, step=0).operator == "console:tab3"
    # A decision that names no step is checked against the proposal id only (by the loop thread).
    meant = to_loop(oc.Approve(gate="incision", proposal_id=(9, 1)), _at_incision())
    assert isinstance(meant, Decide) and meant.decision.operator == "headless"
    with pytest.raises(TypeError):
        oc.Pause(3, 0)  # the base fields are keyword-only
    with pytest.raises(ValueError, match="autonomous"):
        oc.as_mode("manual")


def test_send_answers_accepted_or_the_refusal(tiny_scene):
    """The port's one entry point: what is refused before the queue comes back as a Refusal at once; a
    setting is queued as sent (the audit trail names the tab); Reset stop waits for the loop thread's answer.
    The test thread plays the loop thread (``hold`` applies the queued commands)."""
    from bro_console.loop.runner import LoopRunner
    from bro_console.loop.settings import LoopSettings
    from bro_console.loop.simulation import simulated_loop

    loop = simulated_loop(tiny_scene, 3, LoopSettings(max_steps=1, mc_samples=20, plane_samples=50, seed=1,
                                                      mode="supervised"))
    runner = LoopRunner(loop)
    tab = dict(client_id=5, step=0, session="ops")
    bad = runner.send(oc.SetAcquisition(name="nonsense", **tab))
    assert isinstance(bad, Refusal) and "nonsense" in bad.reason
    assert runner.send(oc.Approve(gate="retraction", **tab)) == Refusal("no proposal is waiting for a decision")
    assert runner.send(oc.PickQueryPoint(index=0, gate=None, **tab)) == Accepted()  # an inspect click: nothing
    pause = oc.Pause(**tab)
    assert runner.send(pause) == Accepted()  # queued
    assert not loop.hold(timeout_s=0.3)  # applies it (and stays paused)
    assert loop.command_log()[-1].command is pause and loop.command_log()[-1].command.operator == "console:ops/tab5"

    assert runner.send(oc.EmergencyStop(client_id=oc.ESTOP_ENDPOINT, step=0)) == Accepted()  # at once
    assert loop.emergency_stopped
    answers: list = []
    sender = threading.Thread(target=lambda: answers.append(runner.send(oc.ResetStop(**tab))))
    sender.start()
    while sender.is_alive():
        loop.hold(timeout_s=0.2)
    assert answers == [Accepted()] and not loop.emergency_stopped
    sender = threading.Thread(target=lambda: answers.append(runner.send(oc.ResetStop(**tab))))
    sender.start()
    while sender.is_alive():
        loop.hold(timeout_s=0.2)
    assert answers[1] == Refusal("there is no emergency stop to reset")
