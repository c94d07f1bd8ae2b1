"""Sessions written before the typed step record (schema 1, ``extras.*`` arrays) still read (read-only, as
they are) and resume after ``sessions migrate`` (never migrated in place by opening them).

``data/v1_session.db`` was written by commit a389475 (the last one with the ``extras`` dict and schema 1):
one step of ``tests/loop/tiny_box.toml`` (scene seed 3, loop seed 5, max_steps 3), whose executed q* was
query point 42.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import resume_simulated_loop
from bro_console.store import SessionStore
from bro_console.store.session_store import SCHEMA_VERSION, migrate_store

V1 = Path(__file__).parent / "data" / "v1_session.db"


def _copy(tmp_path: Path) -> Path:
    path = tmp_path / "old.db"
    shutil.copy(V1, path)
    return path


def _user_version(path: Path) -> int:
    """PRAGMA user_version read from the file header (offset 60), without opening a connection."""
    return int.from_bytes(path.read_bytes()[60:64], "big")


def test_a_schema_1_session_reads_with_its_details(tmp_path):
    path = _copy(tmp_path)
    assert _user_version(path) == 1
    store = SessionStore(path, read_only=True)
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
    store.close()
    assert path.read_bytes() == V1.read_bytes() and sorted(p.name for p in tmp_path.iterdir()) == ["old.db"]


def test_an_old_schema_is_refused_for_writing_and_migrated_with_a_backup(tmp_path):
    path = _copy(tmp_path)
    with pytest.raises(ValueError, match="older schema version 1.*sessions migrate"):
        SessionStore(path, create=False)
    assert path.read_bytes() == V1.read_bytes()
    assert migrate_store(path) == (1, tmp_path / "old.db.v1.bak")
    backup = SessionStore(tmp_path / "old.db.v1.bak", read_only=True)
    assert _user_version(backup.path) == 1 and backup.step(1, 0).executed.q_star_index == 42
    assert _user_version(path) == SCHEMA_VERSION
    assert migrate_store(path) == (SCHEMA_VERSION, None)
    with pytest.raises(FileExistsError, match="backup"):
        migrate_store(_copy(tmp_path))


def test_a_schema_1_session_resumes_and_appends(tmp_path, untrained_ensemble):
    path = _copy(tmp_path)
    migrate_store(path)
    store = SessionStore(path, create=False)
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
    store = SessionStore(_copy(tmp_path), read_only=True)
    (stored,) = store.sessions()
    (summary,) = store.step_summaries(stored.id)
    details = summary.to_json()
    assert details["executed_retraction"]["q_star"] == 42 and details["planned_retraction"] is None
    assert details["next_proposal"]["q_star"] == store.step(stored.id, 0).proposal.acquisition_index
