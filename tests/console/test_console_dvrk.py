"""The console on the emulated dVRK in headless Chromium: the operator's cut confirmation is a gate.

The arm is the emulated PSM over a real ROS master (CRTK topics only); the camera and the tissue are the
simulator's. The dVRK cannot cut: after the incision is approved the loop opens its cut gate, and the
operator's "cut made" (Approve) is a decision like every other: it names the gate's proposal id, goes
through the loop's command queue and audit trail, is refused when stale, and is stored with the operator
session, tab and time (and printed by ``sessions show``).
"""

from __future__ import annotations

import contextlib
import shutil
import time

import numpy as np
import pytest
from test_console_loop import _operated, _pid
from waits import visible_text, wait_until

from bro_console.cli import main as cli_main
from bro_console.loop import commands as oc
from bro_console.loop.settings import LoopSettings
from bro_console.loop.shared_state import Decide
from bro_console.store import SessionStore

pytest.importorskip("playwright")
pytestmark = pytest.mark.skipif(shutil.which("rosmaster") is None, reason="rosmaster is not installed")


@pytest.fixture(scope="module")
def master():
    from bro_console.robot.ros_processes import shared_rosmaster

    return shared_rosmaster()  # one per test process (rospy allows one node); stopped at exit


def test_cut_confirmation_is_an_audited_gate_and_a_stale_one_is_refused(tmp_path, master, tiny_scene,
                                                                        untrained_ensemble, capsys, browser):
    from bro_console.loop.emulated_dvrk import emulated_dvrk_loop

    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=2, mc_samples=50, plane_samples=200, seed=1,
                            confirm_empty_incisions=True)
    session = emulated_dvrk_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble,
                                 master_uri=master.uri)
    loop = session.loop
    with contextlib.ExitStack() as cleanup:
        cleanup.callback(session.close)  # after the console and the loop (the emulator and the ROS master)
        page, controller = cleanup.enter_context(_operated(loop, store, browser, world=session.world))
        console = controller.console
        (tab,) = console.gate.operator_ids
        approve = page.get_by_role("button", name="Approve")
        wait_until(lambda: loop.pending()[0] == "retraction", what="the retraction gate")
        approve.click()
        wait_until(lambda: loop.pending()[0] == "incision", what="the incision gate (after the CRTK retraction)")
        visible = int(np.flatnonzero(loop.pending()[1].visible)[0])
        # An edit acts only on what the tab drew: wait until its panel shows the incision proposal.
        wait_until(lambda: console.on_screen(tab).proposal_id == _pid(loop), what="the incision drawn in the tab")
        controller.on_command(oc.PickQueryPoint(client_id=tab, step=0, index=visible, gate="incision", edit=True,
                                                proposal_id=_pid(loop)))
        wait_until(lambda: visible in loop.pending()[1].indices, what="the incision override")
        incision = loop.snapshot()
        visible_text(page, "operator override")
        approve.click()
        wait_until(lambda: loop.pending()[0] == "cut", what="the cut gate (the dVRK cannot cut)")
        visible_text(page, "cut at the")
        cut = loop.snapshot()
        np.testing.assert_array_equal(cut.proposal.indices, incision.proposal.indices)
        assert store.session(loop.session_id).n_steps == 0  # nothing is recorded before the operator answers

        # A second Approve that still names the incision (a double click, a lagging tab) is no "cut made".
        before = len(loop.command_log())
        for stale in (oc.Approve(client_id=tab, step=0, gate="incision", proposal_id=(incision.gate_id, incision.revision)),
                      oc.Approve(client_id=tab, step=0, gate="cut", proposal_id=(incision.gate_id, incision.revision)),
                      oc.Approve(client_id=tab, step=0, gate="cut")):  # and none that names no proposal
            controller.on_command(stale)
        visible_text(page, "Refused")
        refused = [e for e in loop.command_log()[before:] if isinstance(e.command, Decide)]
        assert len(refused) == 3 and not any(e.result.accepted for e in refused)
        assert loop.pending()[0] == "cut" and store.session(loop.session_id).n_steps == 0

        # The arm panel follows the emulated arm over CRTK: its operating state and measured joints.
        controller.refresh_panels()
        readout = console.arm.readout
        assert readout is not None and readout.state.startswith("ENABLED") and readout.tool_to_scene is not None
        np.testing.assert_allclose(readout.joints, loop.driver.joint_state().positions, atol=1e-3)

        clicked = time.time()
        approve.click()  # "the cut is made"
        wait_until(lambda: store.session(loop.session_id).n_steps == 1, what="the step in the store")
        record = store.step(loop.session_id, 0)
        assert record.driver_state["driver"] == "DvrkDriver" and len(record.driver_state["joints"]) == 6
        assert [(d.gate, d.kind) for d in record.decisions][-2:] == [("incision", "approve"), ("cut", "approve")]
        confirmation = record.decisions[-1]
        assert confirmation.operator == f"console:{console.gate.session(tab).label}/tab{tab}"
        assert confirmation.payload["gate_id"] == cut.gate_id and confirmation.payload["revision"] == cut.revision
        assert confirmation.payload["incision_indices"] == [int(i) for i in cut.proposal.indices]
        assert confirmation.payload["performed"] is True and clicked - 1.0 <= confirmation.time_s <= time.time()
        np.testing.assert_array_equal(record.executed_incision, cut.proposal.indices)
        assert record.cut[cut.proposal.indices].all()
        accepted = [e for e in loop.command_log() if isinstance(e.command, Decide) and e.command.decision.gate == "cut"
                    and e.result.accepted]
        assert [e.command.decision.operator for e in accepted] == [confirmation.operator]  # in the audit trail

    assert cli_main(["sessions", "show", str(tmp_path / "s.db"), str(loop.session_id)]) == 0
    shown = capsys.readouterr().out
    assert (f"cut made at {len(cut.proposal.indices)} points: confirmed by {confirmation.operator}" in shown
            and f"on proposal {cut.gate_id} rev {cut.revision}" in shown)
