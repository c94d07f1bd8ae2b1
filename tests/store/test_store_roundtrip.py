"""Bit-exact round trip of every field through a real SQLite file, ordering and validation rules."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest
from store_factory import DETAIL_ARRAYS, make_info, make_record

from bro_console.core.sbhm import SBHM
from bro_console.records import LabelCounts, Proposal, StepRecord, restore_rng, rng_state
from bro_console.store import (
    Replay,
    SessionNotFoundError,
    SessionStore,
    StepNotFoundError,
    StepOrderError,
)


def bits_equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Same dtype, shape and raw bytes (stricter than array_equal: -0.0 != 0.0)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_records_identical(got: StepRecord, want: StepRecord) -> None:
    for name in ("cloud", "cloud_colors", "probabilities", "mu_f", "sigma_f"):
        assert bits_equal(getattr(got, name), getattr(want, name)), name
    for name in ("points", "ones", "total"):
        assert bits_equal(getattr(got.observations, name), getattr(want.observations, name)), name
    assert got.sbhm_state.keys() == want.sbhm_state.keys()
    for key, value in want.sbhm_state.items():
        if isinstance(value, np.ndarray):
            assert bits_equal(got.sbhm_state[key], value), key
        else:
            assert type(got.sbhm_state[key]) is type(value) and got.sbhm_state[key] == value, key
    for name in DETAIL_ARRAYS:
        assert bits_equal(getattr(got, name), getattr(want, name)), name
    assert got.executed.q_star_index == want.executed.q_star_index and got.executed.performed == want.executed.performed
    assert bits_equal(got.executed.plane, want.executed.plane)
    assert (got.acquisition, got.em_iterations) == (want.acquisition, want.em_iterations)
    assert got.planned.q_star_index == want.planned.q_star_index and bits_equal(got.planned.plane, want.planned.plane)
    assert bits_equal(got.executed_incision, want.executed_incision)
    assert got.proposal.acquisition_index == want.proposal.acquisition_index
    assert bits_equal(got.proposal.plane, want.proposal.plane)
    assert bits_equal(got.proposal.incision_indices, want.proposal.incision_indices)
    assert got.decisions == want.decisions
    assert got.timings_s == want.timings_s and got.driver_state == want.driver_state
    assert got.metrics == want.metrics and got.rng_state == want.rng_state
    assert (got.index, got.created_s) == (want.index, want.created_s)


def test_every_field_round_trips_bit_exact(tmp_path):
    store = SessionStore(tmp_path / "s.db")
    info = make_info()
    session_id = store.create_session(info)
    records = [make_record(i) for i in range(3)]
    for record in records:
        store.append_step(session_id, record)
    store.close()

    reopened = SessionStore(tmp_path / "s.db", create=False)
    stored = reopened.session(session_id)
    assert stored.n_steps == 3 and stored.info.scene == "box" and stored.info.settings == info.settings
    assert bits_equal(stored.info.query_points, info.query_points)
    assert stored.info.code_version and stored.info.seed == 7
    for record in records:
        assert_records_identical(reopened.step(session_id, record.index), record)
    assert_records_identical(reopened.last_step(session_id), records[-1])
    assert [r.index for r in reopened.steps(session_id)] == [0, 1, 2]


def test_compressed_store_is_also_bit_exact_and_asymmetric_matrices_survive(tmp_path):
    record = make_record(0)
    assert not np.array_equal(record.sigma_f, record.sigma_f.T)  # the factory's Sigma_f is not symmetric
    symmetric_precision = record.sbhm_state["precision"]
    assert np.array_equal(symmetric_precision, symmetric_precision.T)
    store = SessionStore(tmp_path / "deflated.db", compress=True)
    session_id = store.create_session(make_info())
    store.append_step(session_id, record)
    assert_records_identical(store.step(session_id, 0), record)


def test_signed_zeros_in_a_symmetric_looking_matrix_are_kept(tmp_path):
    record = make_record(0)
    precision = record.sbhm_state["precision"].copy()
    precision[0, 1], precision[1, 0] = 0.0, -0.0  # equal as numbers, different bits
    state = dict(record.sbhm_state, precision=precision)
    record = StepRecord(**{**record.__dict__, "sbhm_state": state})
    store = SessionStore(tmp_path / "z.db")
    session_id = store.create_session(make_info())
    store.append_step(session_id, record)
    got = store.step(session_id, 0).sbhm_state["precision"]
    assert np.signbit(got[1, 0]) and not np.signbit(got[0, 1])


def test_real_sbhm_state_restores_the_same_map(tmp_path):
    info = make_info(n_side=6)
    rng = np.random.default_rng(3)
    sbhm = SBHM(info.query_points, gamma=1e4, prior_variance=1e4)
    labels = (info.query_points[:, 0] > 0.012).astype(np.int64)
    sbhm.update(info.query_points, labels, n_iter=5)
    base = make_record(0, n_side=6)
    record = StepRecord(**{**base.__dict__, "sbhm_state": sbhm.to_dict(),
                           "observations": LabelCounts.from_labels(info.query_points, labels),
                           "rng_state": rng_state(rng)})
    store = SessionStore(tmp_path / "sbhm.db")
    session_id = store.create_session(info)
    store.append_step(session_id, record)
    restored = SBHM.from_dict(store.last_step(session_id).sbhm_state)
    assert bits_equal(restored.precision, sbhm.precision) and bits_equal(restored.mean, sbhm.mean)
    assert bits_equal(restored.predict_mean(info.query_points), sbhm.predict_mean(info.query_points))
    # the stored generator continues exactly where the run's generator was
    assert bits_equal(restore_rng(store.last_step(session_id).rng_state).normal(size=8), rng.normal(size=8))


def test_local_sbhm_state_and_marginal_sigma_f_restore_the_same_moments(tmp_path):
    """A map updated by the local solver (issue 25) is stored without mean/precision, with (N,) Sigma_f."""
    from bro_console.console.from_record import record_moments
    from bro_console.core.sbhm_local import LocalSettings

    info = make_info(n_side=6)
    sbhm = SBHM(info.query_points, gamma=1e4, prior_variance=1.0)
    labels = (info.query_points[:, 0] > 0.012).astype(np.int64)
    sbhm.update(info.query_points, labels, n_iter=5, solver="local", local_settings=LocalSettings(0.01, 0.01))
    moments = sbhm.predictive_moments(info.query_points)
    base = make_record(0, n_side=6)
    record = StepRecord(**{**base.__dict__, "sbhm_state": sbhm.to_dict(), "sigma_f": moments.variance.copy(),
                           "mu_f": moments.mu, "observations": LabelCounts.from_labels(info.query_points, labels)})
    assert "precision" not in record.sbhm_state
    store = SessionStore(tmp_path / "local.db")
    session_id = store.create_session(info)
    store.append_step(session_id, record)
    got = store.last_step(session_id)
    assert bits_equal(got.sigma_f, record.sigma_f) and bits_equal(got.marginal_variances, moments.variance)
    assert bits_equal(record_moments(got).variance, moments.variance)
    with pytest.raises(ValueError, match="data_weights"):
        StepRecord(**{**record.__dict__, "sbhm_state": dict(record.sbhm_state, data_weights=np.ones(3))})


def row_count(path) -> int:
    with sqlite3.connect(path) as conn:
        return conn.execute("SELECT count(*) FROM steps").fetchone()[0]


def test_duplicate_and_out_of_order_steps_are_refused_and_nothing_is_written(tmp_path):
    store = SessionStore(tmp_path / "o.db")
    session_id = store.create_session(make_info())
    with pytest.raises(StepOrderError, match="next step index is 0; got 1"):
        store.append_step(session_id, make_record(1))
    store.append_step(session_id, make_record(0))
    with pytest.raises(StepOrderError, match="got 0"):
        store.append_step(session_id, make_record(0))
    with pytest.raises(StepOrderError, match="got 2"):
        store.append_step(session_id, make_record(2))
    assert row_count(tmp_path / "o.db") == 1 and store.session(session_id).n_steps == 1
    store.append_step(session_id, make_record(1))
    assert store.session(session_id).n_steps == 2


def test_arrays_changed_in_place_after_construction_are_refused_too(tmp_path):
    store = SessionStore(tmp_path / "m.db")
    session_id = store.create_session(make_info())
    record = make_record(0)
    record.sigma_f[3, 4] = np.nan
    with pytest.raises(ValueError, match="sigma_f must be finite"):
        store.append_step(session_id, record)
    with pytest.raises(ValueError, match="must be a StepRecord"):
        store.append_step(session_id, {"index": 0})
    assert row_count(tmp_path / "m.db") == 0 and store.session(session_id).n_steps == 0


def test_wrong_session_size_unknown_session_and_missing_step(tmp_path):
    store = SessionStore(tmp_path / "w.db")
    session_id = store.create_session(make_info(n_side=5))
    with pytest.raises(ValueError, match="25"):
        store.append_step(session_id, make_record(0, n_side=4))
    with pytest.raises(SessionNotFoundError):
        store.append_step(session_id + 1, make_record(0))
    with pytest.raises(StepNotFoundError):
        store.step(session_id, 0)
    assert store.last_step(session_id) is None and row_count(tmp_path / "w.db") == 0


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("cloud", np.array([[0.0, np.nan, 0.0]]), "cloud must be finite"),
        ("cloud", np.zeros((4, 2)), r"cloud must have shape \(n, 3\)"),
        ("probabilities", np.full((2, 25, 3), 0.5), "sum to 1"),
        ("probabilities", np.full((2, 24, 3), 1 / 3), "mu_f must have shape"),
        ("mu_f", np.full(25, 1.5), r"values in \[0, 1\]"),
        ("sigma_f", np.zeros((25, 24)), r"sigma_f must have shape \(25, 25\)"),
        ("sigma_f", np.full((25, 25), np.inf), "sigma_f must be finite"),
        ("timings_s", {"update": -1.0}, "timings_s"),
        ("driver_state", {"x": float("nan")}, "driver_state must be JSON"),
        ("rng_state", {"seed": 1}, "rng_state"),
        ("proposal", Proposal(25, np.array([1.0, 0.0, 0.0])), r"acquisition_index 25 is not in \[0, 25\)"),
    ],
)
def test_bad_records_are_refused_at_construction(field, value, message):
    base = make_record(0)
    with pytest.raises(ValueError, match=message):
        StepRecord(**{**base.__dict__, field: value})


def test_bad_sbhm_state_and_proposal_are_refused():
    base = make_record(0)
    state = dict(base.sbhm_state, precision=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="precision"):
        StepRecord(**{**base.__dict__, "sbhm_state": state})
    state = dict(base.sbhm_state, mean=np.full(26, np.nan))
    with pytest.raises(ValueError, match="finite"):
        StepRecord(**{**base.__dict__, "sbhm_state": state})
    with pytest.raises(ValueError, match="both set or both None"):
        Proposal(3, None)
    with pytest.raises(ValueError, match="distinct"):
        Proposal(None, None, np.array([1, 1]))
    with pytest.raises(ValueError, match="0 <= ones <= total"):
        LabelCounts(np.zeros((2, 2)), np.array([2, 0]), np.array([1, 1]))


def test_corrupt_file_is_reported(tmp_path):
    path = tmp_path / "junk.db"
    path.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ValueError, match="not a usable session store"):
        SessionStore(path)
    with pytest.raises(FileNotFoundError):
        SessionStore(tmp_path / "missing.db", create=False)


def _stored(path, n_steps: int):
    """A store at ``path`` with one session of ``n_steps`` synthetic steps: (store, session id, records)."""
    store = SessionStore(path)
    session_id = store.create_session(make_info())
    records = [make_record(i) for i in range(n_steps)]
    for record in records:
        store.append_step(session_id, record)
    return store, session_id, records


def test_replay_steps_forward_and_back_without_recomputing(tmp_path):
    store, session_id, records = _stored(tmp_path / "r.db", 4)
    replay = Replay(store, session_id, cache_size=2)
    assert len(replay) == 4 and replay.position == 0
    assert_records_identical(replay.current, records[0])
    assert replay.next().index == 1 and replay.next().index == 2
    assert replay.previous().index == 1
    assert_records_identical(replay.seek(-1), records[3])
    with pytest.raises(IndexError, match="last step"):
        replay.next()
    assert replay.position == 3
    with pytest.raises(IndexError, match="out of range"):
        replay.seek(4)
    assert replay.seek(0).index == 0
    with pytest.raises(IndexError, match="first step"):
        replay.previous()
    store.append_step(session_id, make_record(4))
    assert len(replay) == 4 and replay.refresh() == 5 and replay.seek(4).index == 4


def test_export_writes_npz_and_json_per_step(tmp_path):
    import json

    store = SessionStore(tmp_path / "e.db")
    session_id = store.create_session(make_info())
    records = [make_record(i) for i in range(2)]
    for record in records:
        store.append_step(session_id, record)
    written = store.export(session_id, tmp_path / "out")
    names = sorted(p.name for p in written)
    assert names == ["session.json", "session.npz", "step_0000.json", "step_0000.npz", "step_0001.json",
                     "step_0001.npz"]
    with np.load(tmp_path / "out" / "step_0001.npz") as npz:
        assert bits_equal(npz["sbhm.precision"], records[1].sbhm_state["precision"])
        assert bits_equal(npz["sigma_f"], records[1].sigma_f)
    meta = json.loads((tmp_path / "out" / "step_0001.json").read_text())
    assert meta["next_proposal"]["q_star"] == records[1].proposal.acquisition_index
    assert meta["executed_retraction"]["q_star"] == records[1].executed.q_star_index
    assert meta["planned_retraction"]["q_star"] == records[1].planned.q_star_index
    assert meta["executed_incision"] == records[1].executed_incision.tolist()
    assert meta["decisions"][1]["operator"] == "client-3 (surgeon)"
    with pytest.raises(FileExistsError):
        store.export(session_id, tmp_path / "out")


def test_step_summaries_say_what_each_step_planned_and_executed(tmp_path):
    from bro_console.store.codec import step_details

    store, session_id, records = _stored(tmp_path / "s.db", 2)
    for summary, record in zip(store.step_summaries(session_id), records):
        shown = summary.to_json()
        assert shown["planned_retraction"]["q_star"] == record.planned.q_star_index
        assert shown["executed_retraction"] == {"q_star": record.executed.q_star_index,
                                                "plane": record.executed.plane.tolist(),
                                                "performed": record.executed.performed,
                                                "q_star_exposed": record.q_star_exposed}
        assert shown["executed_incision"] == record.executed_incision.tolist()
        assert shown["next_proposal"]["q_star"] == record.proposal.acquisition_index
        assert {k: shown[k] for k in step_details(record)} == step_details(record)
