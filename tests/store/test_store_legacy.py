"""Sessions written before the typed step record (schema 1, ``extras.*`` arrays) still read and resume.

``data/v1_session.db`` was written by commit a389475 (the last one with the ``extras`` dict and schema 1):
one step of ``tests/loop/tiny_box.toml`` (scene seed 3, loop seed 5, max_steps 3), whose executed q* was
query point 42.
"""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np

from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import resume_simulated_loop
from bro_console.store import SessionStore
from bro_console.store.session_store import SCHEMA_VERSION

V1 = Path(__file__).parent / "data" / "v1_session.db"


def _copy(tmp_path: Path) -> Path:
    path = tmp_path / "old.db"
    shutil.copy(V1, path)
    return path


def test_a_schema_1_session_reads_with_its_details(tmp_path):
    path = _copy(tmp_path)
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == 1
    store = SessionStore(path, create=False)
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION  # migrated
    (stored,) = store.sessions()
    record = store.step(stored.id, 0)
    assert record.executed is not None and record.executed.q_star_index == 42 and record.executed.performed
    n = len(stored.info.query_points)
    assert record.visible.shape == record.cut.shape == record.truth.shape == (n,)
    assert record.visible.dtype == bool and record.em_iterations == 20
    assert record.acquisition == "" and record.truth_visible is None
    assert record.metrics.incision_accuracy_any_disc is None
    assert store.step_summaries(stored.id)[0].index == 0
    # Settings stored before plane families existed were run with free-offset planes.
    assert LoopSettings.from_json(stored.info.settings["loop"]).plane_family == "free"


def test_a_schema_1_session_resumes_and_appends(tmp_path, untrained_ensemble):
    store = SessionStore(_copy(tmp_path), create=False)
    (stored,) = store.sessions()
    loop = resume_simulated_loop(store, stored.id, classifier=untrained_ensemble)
    assert loop.step_index == 1 and loop.settings.plane_family == "free"
    first = store.step(stored.id, 0)
    np.testing.assert_array_equal(loop.cut, first.cut)
    outcome = loop.step()
    assert outcome.record is not None and outcome.record.index == 1
    again = SessionStore(store.path, create=False).step(stored.id, 1)
    assert again.executed.q_star_index == first.proposal.acquisition_index
    assert again.acquisition == "ei"
    loop.events.close()


def test_a_schema_1_session_lists_its_steps_details(tmp_path):
    store = SessionStore(_copy(tmp_path), create=False)
    (stored,) = store.sessions()
    (summary,) = store.step_summaries(stored.id)
    details = summary.to_json()
    assert details["executed_retraction"]["q_star"] == 42 and details["planned_retraction"] is None
    assert details["next_proposal"]["q_star"] == store.step(stored.id, 0).proposal.acquisition_index
