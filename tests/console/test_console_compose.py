"""What the console shows, checked without a browser: the live view's step numbering against replay's,
and :func:`~bro_console.console.compose.compose` alone on each gate."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bro_console.console.app import Console
from bro_console.console.compose import DecisionMap, Progress, Surroundings, compose, stored_view, what_happened
from bro_console.console.controller import ConsoleController
from bro_console.console.replay import stored_step_view
from bro_console.console.scene import SceneOptions
from bro_console.console.view_state import POSTERIOR_MEAN, POSTERIOR_STD
from bro_console.loop.events import Observed, PosteriorReady
from bro_console.loop.gates import NO_CANDIDATES, CutRequest, IncisionProposal
from bro_console.loop.runner import LoopRunner
from bro_console.loop.scene_surface import SimulatedSurface
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.records import OperatorDecision
from bro_console.store import SessionStore


def _plotted(console: Console) -> dict[int, float]:
    """The metrics plot's AUPRC by step, as the status panel holds it."""
    steps, auprc, _entropy = console.status.metrics.data
    return {int(s): float(a) for s, a in zip(steps, auprc)}


def test_live_metrics_put_step_t_at_t_as_replay_does(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="autonomous", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    live = Console(on_command=lambda c: None, port=0, print_url=False, scene_options=SceneOptions(environment_map=None))
    replayed = Console(on_command=lambda c: None, port=0, print_url=False,
                       scene_options=SceneOptions(environment_map=None))
    try:
        controller = ConsoleController(LoopRunner(loop, store), live)  # not started: the test runs the steps
        live.show(controller.live_view())
        assert _plotted(live) == {}  # the prior is no step's record
        for _ in range(2):
            assert loop.step().record is not None
            view = controller.live_view()
            assert view.step == loop.step_index and view.metrics_step == loop.step_index - 1
            live.show(view)
        records = [store.step(loop.session_id, t) for t in range(2)]
        assert _plotted(live) == {t: records[t].metrics.auprc for t in range(2)}
        scene = SimulatedSurface(loop.driver.world)
        for record in records:
            replayed.show(stored_step_view(record, loop.query_points, scene, settings.acquisition, 2))
        assert _plotted(replayed) == _plotted(live)
        np.testing.assert_array_equal(live.status.metrics.data[2], replayed.status.metrics.data[2])  # entropy too
    finally:
        live.stop()
        replayed.stop()
        loop.events.close()


def _surroundings(runner: LoopRunner) -> Surroundings:
    vertices, faces = runner.scene.surface()
    return Surroundings(vertices, faces, runner.scene.cut_discs(), (), runner.scene.camera_pose)


def test_compose_numbers_the_live_step_as_replay_does_and_shows_each_gate(tmp_path, tiny_scene, untrained_ensemble):
    """compose() alone (no console, no browser): the live view of step t carries record t - 1's metrics at
    t - 1, a stored step's at its own index; each gate's proposal and status; the decision-time map."""
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="autonomous", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    try:
        runner = LoopRunner(loop, store)
        around = _surroundings(runner)
        prior = compose(runner.snapshot(), runner.session, None, None, around)
        assert prior.prior and prior.step == 0 and prior.metrics_step is None
        assert prior.acquisition_index == loop.next_retraction.q_star_index  # the first proposal on the prior
        for _ in range(2):
            assert loop.step().record is not None
        last = runner.last_record()
        live = compose(runner.snapshot(), runner.session, last, None, around)
        assert (live.step, live.metrics_step, live.auprc) == (2, 1, last.metrics.auprc)
        assert live.status.split("  \n")[0] == "step 2: ready for the next step"
        stored = stored_view(runner.stored_step(0), runner.session, around, live_step=2, acquisition="ei")
        replayed = stored_step_view(store.step(loop.session_id, 0), loop.query_points, runner.scene, "ei", 2)
        assert (stored.step, stored.metrics_step) == (replayed.step, replayed.metrics_step) == (0, 0)
        assert stored.auprc == replayed.auprc == store.step(loop.session_id, 0).metrics.auprc
        assert "showing stored step 0" in stored.status and stored.arm_links == ()

        n = len(loop.query_points)
        visible = np.ones(n, dtype=bool)
        incision = IncisionProposal(np.array([1, 4]), visible)
        at_incision = replace(runner.snapshot(), gate="incision", gate_id=7, revision=1, proposal=incision,
                              planned=incision, state="awaiting-incision")
        posterior = PosteriorReady(2, np.full(n, 0.25), np.full(n, 0.04), visible)
        cloud = np.array([[0.0, 0.0, 0.01]])
        fresh = DecisionMap.of(posterior, Observed(2, None, cloud))  # the frame is not drawn here
        view = compose(at_incision, runner.session, last, fresh, around)
        assert view.pending_gate == "incision" and view.proposal_id == (7, 1)
        np.testing.assert_array_equal(view.incision_candidates, [1, 4])
        np.testing.assert_allclose(view.layers[POSTERIOR_MEAN], 0.25)  # this step's map, not step 1's
        np.testing.assert_allclose(view.layers[POSTERIOR_STD], 0.2)
        assert view.metrics_step is None and view.auprc is None  # no record's metrics yet
        stale = DecisionMap.of(replace(posterior, step=1), Observed(1, None, cloud))
        assert compose(at_incision, runner.session, last, stale, around).metrics_step == 1  # not this step's

        cut = CutRequest(np.array([1, 4]), loop.query_points[[1, 4]])
        at_cut = replace(at_incision, gate="cut", gate_id=8, revision=0, proposal=cut, planned=cut)
        view = compose(at_cut, runner.session, last, fresh, around)
        assert view.pending_gate == "cut" and view.proposal_id == (8, 0)
        assert view.status == "step 2: cut at the 2 pink points by hand, then Approve (Skip if they were not cut)"
        stopped = compose(replace(at_cut, emergency_stopped=True), runner.session, last, fresh, around)
        assert stopped.status == "step 2: EMERGENCY STOP - the arm is halted"
        faulted = compose(replace(runner.snapshot(), paused=True), runner.session, last, None, around, "LoopError: x")
        assert "not completed (LoopError: x)" in faulted.status
        done = compose(replace(runner.snapshot(), finished=True, step_index=3), runner.session, last, None, around)
        assert done.status.startswith("finished after 3 steps (the 3-step limit was reached)")
    finally:
        loop.events.close()


def test_every_glyph_and_line_is_the_state_now(tmp_path, tiny_scene, untrained_ensemble):
    """compose() alone (issue 22): without a gate the star and plane are the proposal the step starts from
    (after an E-STOP, a pause, a fault), none once the run is over; candidates only at the incision gate;
    paused says paused; an auto-skipped incision and steps that cut nothing are said."""
    settings = LoopSettings(mode="autonomous", max_steps=3, mc_samples=50, plane_samples=200, seed=2)
    loop = simulated_loop(tiny_scene, 3, settings, classifier=untrained_ensemble)
    try:
        runner = LoopRunner(loop)
        around = _surroundings(runner)
        assert loop.step().record is not None
        last = replace(runner.last_record(), proposal=replace(runner.last_record().proposal,
                                                               incision_indices=np.array([2, 3])))
        upcoming = loop.next_retraction
        at_gate = replace(runner.snapshot(), gate="retraction", gate_id=3, proposal=upcoming, planned=upcoming,
                          state="awaiting-retraction")
        shown = compose(at_gate, runner.session, last, None, around)
        assert shown.acquisition_index == upcoming.q_star_index and len(shown.incision_candidates) == 0
        for state in (replace(runner.snapshot(), emergency_stopped=True, state="stopped"),
                      replace(runner.snapshot(), paused=True, state="paused")):
            view = compose(state, runner.session, last, None, around)
            assert view.acquisition_index == upcoming.q_star_index, state  # not step 0's executed star
            np.testing.assert_array_equal(view.lifted_mask, upcoming.lifted_mask)
            assert view.retraction_plane == pytest.approx(upcoming.plane.as_tuple())
            assert len(view.incision_candidates) == 0 and view.pending_gate is None
        done = compose(replace(runner.snapshot(), finished=True), runner.session, last, None, around)
        assert done.acquisition_index is None and done.retraction_plane is None and done.lifted_mask is None
        assert len(done.incision_candidates) == 0

        paused = compose(replace(at_gate, paused=True), runner.session, last, None, around)
        assert paused.status.startswith("step 1: paused at the retraction proposal") and "waiting" not in paused.status

        skipped = replace(last, decisions=(OperatorDecision("incision", "skip", NO_CANDIDATES),))
        assert "Step 0 found no incision candidates" in compose(at_gate, runner.session, skipped, None, around).status
        idle = Progress(limit=2).after(skipped).after(skipped)
        stalled = compose(at_gate, runner.session, skipped, None, around, progress=idle).status
        assert "not progressing" in stalled and "2 steps in a row cut nothing" in stalled and "Stop session" in stalled
        cut = replace(skipped, executed_incision=np.array([2]))
        assert idle.stalled and idle.after(cut).idle_steps == 0
        assert "not progressing" not in compose(at_gate, runner.session, skipped, None, around,
                                                progress=Progress(limit=2).after(skipped)).status
        assert what_happened(replace(at_gate, emergency_stopped=True), skipped, idle) == ""
    finally:
        loop.events.close()
