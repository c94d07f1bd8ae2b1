"""The dissection loop on the simulator: autonomous runs, scripted supervision, faults, bad input, resume."""

import threading

import numpy as np
import pytest
from waits import wait_until

from bro_console.camera.frames import RGBDFrame
from bro_console.loop.events import PosteriorReady, ProposalOpened, StateChanged, StepCommitted
from bro_console.loop.gates import Decision
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import resume_simulated_loop, simulated_loop
from bro_console.store import SessionStore


def settings(**overrides):
    base = dict(max_steps=3, mc_samples=100, plane_samples=200, seed=5, confirm_empty_incisions=True)
    base.update(overrides)
    return LoopSettings(**base)


def test_settings_json_names_every_field_and_round_trips():
    """The stored form's type (LoopSettingsJson) has one key per settings field, with the same types."""
    from dataclasses import fields
    from typing import get_type_hints

    from bro_console.loop.settings import LoopSettingsJson

    settings = LoopSettings(acquisition="ucb", eps=2.5, em_tol=1e-4, blas_threads=None, seed=9)
    assert get_type_hints(LoopSettingsJson) == get_type_hints(LoopSettings)
    assert list(settings.to_json()) == [f.name for f in fields(LoopSettings)]
    assert LoopSettings.from_json(settings.to_json()) == settings


def test_autonomous_run_commits_every_step_and_is_deterministic(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, settings(), store=store, classifier=untrained_ensemble)
    events = []
    loop.subscribe(events.append)
    records = loop.run()
    assert len(records) == loop.step_index == store.session(loop.session_id).n_steps
    assert all(0.0 <= r.metrics.auprc <= 1.0 for r in records)
    assert records[-1].proposal.acquisition_index is None or loop.step_index < 3
    # Each executed q* is lifted by its plane, as proposed at the step before.
    for r in records:
        a, b, c = r.executed.plane
        q = loop.query_points[r.executed.q_star_index]
        assert a * q[0] + b * q[1] >= c
    again = simulated_loop(tiny_scene, 3, settings(), classifier=untrained_ensemble).run()
    for r1, r2 in zip(records, again):
        np.testing.assert_array_equal(r1.mu_f, r2.mu_f)
        assert r1.proposal.acquisition_index == r2.proposal.acquisition_index
    loop.events.close()
    kinds = {type(e) for e in events}
    assert {StateChanged, ProposalOpened, PosteriorReady, StepCommitted} <= kinds
    assert [e.record for e in events if isinstance(e, StepCommitted)] == records


def _drive(loop, script, timeout_s=60.0):
    """Run one step in a thread and answer each pending gate with the next scripted decision."""
    results, outcome = [], {}
    worker = threading.Thread(target=lambda: outcome.setdefault("o", loop.step()))
    worker.start()
    script = list(script)

    def answered_until_done() -> bool:
        gate, proposal = loop.pending()
        if gate is not None and script:
            results.append((script[0], loop.submit(script.pop(0)), proposal))
        return not worker.is_alive()

    try:
        wait_until(answered_until_done, timeout_s, "the scripted step to end", poll_s=0.01)
    finally:
        if worker.is_alive():
            loop.emergency_stop()  # never leave a thread waiting at a gate
        worker.join(timeout=5.0)
    assert not script, f"decisions left unused: {script}"
    return outcome["o"], results


def test_supervised_run_with_scripted_decisions(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, settings(mode="supervised"), store=store, classifier=untrained_ensemble)
    n = loop.query_points.shape[0]
    target = (loop.next_retraction.q_star_index + n // 2) % n
    script = [
        Decision("incision", "approve", "alice"),  # wrong gate first: refused
        Decision("retraction", "override", "alice", q_star_index=n + 5),  # not a query point: refused
        Decision("retraction", "override", "alice", q_star_index=target),  # re-planned for the new q*
        Decision("retraction", "approve", "alice"),
        Decision("incision", "override", "alice", incision_indices=(0,)),
        Decision("incision", "approve", "alice"),
    ]
    outcome, results = _drive(loop, script)
    accepted = [r.accepted for _, r, _ in results]
    assert accepted[:3] == [False, False, True]  # wrong gate, bad q*, good q*
    refusals = [r.reason for _, r, _ in results if not r.accepted]
    assert any("query point index" in reason for reason in refusals)
    record = outcome.record
    assert record is not None and store.session(loop.session_id).n_steps == 1
    assert record.executed.q_star_index == target
    a, b, c = record.executed.plane
    q = loop.query_points[target]
    assert a * q[0] + b * q[1] >= c
    operators = {d.operator for d in record.decisions}
    assert operators == {"alice"}
    kinds = [(d.gate, d.kind) for d in record.decisions]
    assert ("retraction", "override") in kinds and ("retraction", "approve") in kinds
    # The incision override was valid only if point 0 was visible; otherwise it was refused with a reason.
    visible0 = bool(record.visible[0])
    incision_override = [r for d, r, _ in results if d.gate == "incision" and d.kind == "override"][0]
    assert incision_override.accepted == visible0
    if not visible0:
        assert "occluded" in incision_override.reason
    loop.events.close()


def test_invalid_plane_override_is_refused_and_proposal_stays(tiny_scene, untrained_ensemble):
    loop = simulated_loop(tiny_scene, 3, settings(mode="supervised"), classifier=untrained_ensemble)
    proposal = loop.next_retraction
    q = loop.query_points[proposal.q_star_index]
    # A plane whose lifted side excludes q*: a x + b y >= c with c beyond q*.
    bad = (1.0, 0.0, float(q[0]) + 0.05)
    script = [Decision("retraction", "override", "bob", plane=bad), Decision("retraction", "stop", "bob")]
    outcome, results = _drive(loop, script)
    assert not results[0][1].accepted and "does not lift q*" in results[0][1].reason
    assert outcome.record is None and loop.step_index == 0 and loop.next_retraction is proposal
    loop.events.close()


class _FaultyCamera:
    """Wraps the real SimDriver; its camera returns an unusable frame for the next ``n_bad`` observations."""

    def __init__(self, driver, n_bad, value):
        self.driver, self.n_bad, self.value = driver, n_bad, value

    def observe(self):
        frame = self.driver.observe()
        if self.n_bad > 0:
            self.n_bad -= 1
            return RGBDFrame(np.full_like(frame.depth_m, self.value), frame.color, frame.intrinsics,
                             frame.camera_to_scene)
        return frame

    def __getattr__(self, name):
        return getattr(self.driver, name)


@pytest.mark.parametrize("value, message", [(np.nan, "all NaN"), (0.0, "cloud is empty")])
def test_bad_observation_changes_nothing(tmp_path, tiny_scene, untrained_ensemble, value, message):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, settings(), store=store, classifier=untrained_ensemble)
    loop.driver = _FaultyCamera(loop.driver, 1, value)
    mean, precision = loop.sbhm.mean.copy(), loop.sbhm.precision.copy()
    proposal = loop.next_retraction
    outcome = loop.step()
    assert outcome.record is None and message in outcome.reason
    assert loop.step_index == 0 and loop.next_retraction is proposal and loop.state == "fault"
    np.testing.assert_array_equal(loop.sbhm.mean, mean)
    np.testing.assert_array_equal(loop.sbhm.precision, precision)
    assert store.session(loop.session_id).n_steps == 0
    assert loop.driver.last_motion() is None  # the tissue was released
    # The next attempt with a working camera goes through.
    assert loop.step().record is not None and store.session(loop.session_id).n_steps == 1
    loop.events.close()


def test_emergency_stop_during_retraction(tmp_path, tiny_scene, untrained_ensemble):
    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, settings(), store=store, classifier=untrained_ensemble)
    states = []
    loop.subscribe(lambda e: states.append(e.state) if isinstance(e, StateChanged) else None)
    mid_motion = threading.Event()

    def hold_after_the_first_load_step(frame) -> None:  # the arm waits mid-motion for the stop, on any machine
        mid_motion.set()
        wait_until(lambda: loop.emergency_stopped, 60.0, "the emergency stop mid-retraction")

    loop.driver.stream_motion(hold_after_the_first_load_step)
    outcome = {}
    worker = threading.Thread(target=lambda: outcome.setdefault("o", loop.step()))
    worker.start()
    assert mid_motion.wait(60.0), "the retraction never settled a load step"
    assert loop.state == "retracting"
    loop.emergency_stop()
    worker.join(timeout=30)
    assert outcome["o"].record is None and "emergency" in outcome["o"].reason.lower()
    assert loop.emergency_stopped and loop.state == "stopped"
    assert store.session(loop.session_id).n_steps == 0
    assert loop.step().record is None  # refuses to go on after an e-stop
    loop.events.close()


def test_logit_noise_is_drawn_per_step_not_from_history(tiny_scene, untrained_ensemble):
    """The noise study's single noisy member: the loop reseeds its noise every step, so a run's noise does
    not depend on what the classifier was asked before (which is what makes a resumed run exact)."""
    from bro_console.perception.ensemble import AttachmentEnsemble

    noisy = AttachmentEnsemble(untrained_ensemble.net, logit_noise_std=2.0).member(0)
    first = simulated_loop(tiny_scene, 4, settings(max_steps=2), classifier=noisy).run()
    noisy.predict_proba(first[0].cloud, first[0].cloud * [1, 1, 0])  # advance the noise generator
    second = simulated_loop(tiny_scene, 4, settings(max_steps=2), classifier=noisy).run()
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a.probabilities, b.probabilities)


def test_resume_continues_exactly(tmp_path, tiny_scene, untrained_ensemble):
    classifier = untrained_ensemble
    path = tmp_path / "s.db"
    full = simulated_loop(tiny_scene, 4, settings(max_steps=4), classifier=classifier).run()
    first = simulated_loop(tiny_scene, 4, settings(max_steps=4), store=SessionStore(path), classifier=classifier)
    first.run(max_steps=2)
    session = first.session_id
    del first  # the process "dies" between steps; only the file survives
    resumed = resume_simulated_loop(SessionStore(path), session, classifier=classifier)
    assert resumed.step_index == 2
    rest = resumed.run()
    assert len(rest) == len(full) - 2
    for a, b in zip(full[2:], rest):
        np.testing.assert_array_equal(a.mu_f, b.mu_f)
        np.testing.assert_array_equal(a.sbhm_state["precision"], b.sbhm_state["precision"])
        assert a.proposal.acquisition_index == b.proposal.acquisition_index


class _CameraWithTable:
    """Wraps the real SimDriver; its frames also see the resection surface (a table), as a real camera does."""

    def __init__(self, driver):
        self.driver = driver

    def observe(self):
        frame = self.driver.observe()
        k, pose = frame.intrinsics, frame.camera_to_scene
        v, u = np.mgrid[0:k.height, 0:k.width]
        rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, dtype=float)], -1) @ pose[:3, :3].T
        table = -pose[2, 3] / rays[..., 2]  # depth along the optical axis where the ray meets z = 0
        depth = np.where(frame.depth_m > 0, frame.depth_m, np.where(table > 0, table, 0.0)).astype(np.float32)
        return RGBDFrame(depth, frame.color, k, pose)

    def __getattr__(self, name):
        return getattr(self.driver, name)


def test_segmentation_removes_the_table_from_real_style_clouds(tiny_scene, untrained_ensemble):
    plain = simulated_loop(tiny_scene, 3, settings(max_steps=1), classifier=untrained_ensemble)
    tissue_only = plain.step().record.cloud
    loop = simulated_loop(tiny_scene, 3, settings(max_steps=1, segment_tissue=True), classifier=untrained_ensemble)
    loop.driver = _CameraWithTable(loop.driver)
    cloud = loop.step().record.cloud
    assert abs(len(cloud) - len(tissue_only)) < 0.1 * len(tissue_only)  # the table points are gone
    assert np.percentile(cloud[:, 2], 5) > 0.002
