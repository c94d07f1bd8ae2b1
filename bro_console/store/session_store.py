"""SQLite session store: one ``sessions`` row per run, one ``steps`` row per step, one transaction each.

Durability model: the file is in WAL mode with ``synchronous=FULL``, and a step is one INSERT plus the
session's step counter in a single ``BEGIN IMMEDIATE ... COMMIT``; a process killed before COMMIT leaves
the file exactly as it was after the previous step (SQLite rolls the WAL tail back on the next open).
Readers in other threads or processes see whole committed steps only and are never blocked by the writer.
Arrays are encoded before the write transaction starts, so the write lock is held for the INSERT alone.
"""

from __future__ import annotations

import dataclasses
import json
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bro_console.provenance import code_git_commit
from bro_console.records import SessionInfo, StepRecord, StoredSession
from bro_console.store.codec import (
    pack_arrays,
    step_details,
    record_from_row,
    state_arrays,
    step_arrays,
    step_row,
    unpack_arrays,
)

SCHEMA_VERSION = 3
"""1: the first schema. 2: ``steps.incision_accuracy_any_disc`` and ``steps.acquisition``. 3: ``steps.details``
(JSON: the planned and executed retraction, the proposed and executed incision, the next proposal).
An older file is migrated in place when it is opened; its old rows read NULL in the new columns (their
details are then decoded from the step's arrays)."""

_MIGRATIONS = {
    1: "ALTER TABLE steps ADD COLUMN incision_accuracy_any_disc REAL; ALTER TABLE steps ADD COLUMN acquisition TEXT;",
    2: "ALTER TABLE steps ADD COLUMN details TEXT;",
}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    created_s     REAL    NOT NULL,
    updated_s     REAL    NOT NULL,
    scene         TEXT    NOT NULL,
    settings      TEXT    NOT NULL,
    seed          INTEGER NOT NULL,
    robot_backend TEXT    NOT NULL,
    code_version  TEXT    NOT NULL,
    git_commit    TEXT,
    query_points  BLOB,
    n_steps       INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS steps (
    session_id        INTEGER NOT NULL REFERENCES sessions(id),
    step_index        INTEGER NOT NULL,
    created_s         REAL    NOT NULL,
    acquisition_index INTEGER,
    plane_a           REAL,
    plane_b           REAL,
    plane_c           REAL,
    n_points          INTEGER NOT NULL,
    n_candidates      INTEGER NOT NULL,
    decisions         TEXT    NOT NULL,
    timings           TEXT    NOT NULL,
    driver_state      TEXT    NOT NULL,
    rng_state         TEXT    NOT NULL,
    auprc             REAL,
    discs_left        INTEGER,
    incision_accuracy REAL,
    arrays            BLOB    NOT NULL,
    sbhm              BLOB    NOT NULL,
    incision_accuracy_any_disc REAL,
    acquisition       TEXT,
    details           TEXT,
    UNIQUE (session_id, step_index)
);
"""

_STEP_COLUMNS = (
    "step_index", "created_s", "acquisition_index", "plane_a", "plane_b", "plane_c", "n_points",
    "n_candidates", "decisions", "timings", "driver_state", "rng_state", "auprc", "discs_left",
    "incision_accuracy", "arrays", "sbhm", "incision_accuracy_any_disc", "acquisition", "details",
)
_SUMMARY_COLUMNS = (
    "step_index", "created_s", "acquisition_index", "n_points", "n_candidates", "decisions", "timings",
    "auprc", "discs_left", "incision_accuracy",
)


class SessionNotFoundError(LookupError):
    """No session with that id in this store."""


class StepNotFoundError(LookupError):
    """No step with that index in that session."""


class StepOrderError(ValueError):
    """A step was appended out of order or twice; nothing was written."""


@dataclass(frozen=True)
class StepSummary:
    """The small columns of a step row (no arrays decoded), for tables and listings."""

    index: int
    created_s: float
    acquisition_index: int | None  # the NEXT step's q* (``details["next_proposal"]``); kept for listings
    n_points: int
    n_candidates: int
    decisions: tuple[str, ...]
    seconds: float
    auprc: float | None
    discs_left: int | None
    incision_accuracy: float | None
    stored_bytes: int
    details: dict[str, Any] = dataclasses.field(default_factory=dict)
    decision_log: tuple[dict[str, Any], ...] = ()

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form (for ``--json`` output)."""
        return {
            "step": self.index, "created_s": self.created_s,
            "n_points": self.n_points, "n_candidates": self.n_candidates, "decisions": list(self.decisions),
            "seconds": self.seconds, "auprc": self.auprc, "discs_left": self.discs_left,
            "incision_accuracy": self.incision_accuracy, "stored_bytes": self.stored_bytes,
            "decision_log": list(self.decision_log), **self.details,
        }


class SessionStore:
    """Sessions and their steps in one SQLite file.

    Args:
        path: the database file; created (with its schema) unless ``create`` is False.
        create: False to refuse a missing file (FileNotFoundError) instead of creating one.
        compress: store arrays with ``np.savez_compressed`` (True) or ``np.savez`` (False, the default):
            the SBHM precision and Sigma_f are full-entropy float64 that deflate only to about 0.88 of
            their size, at 8x the write time (30 x 30 grid: 6.8 vs 7.7 MB, 860 vs 110 ms per step; see
            ``benchmarks/bench_store.py``). Either way the round trip is bit-exact.
        before_commit: fault-injection hook for tests, called inside the step transaction just before
            COMMIT (e.g. to kill the process there).

    Thread-safe: one connection guarded by a lock. Open one store per process.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        create: bool = True,
        compress: bool = False,
        before_commit: Callable[[], None] | None = None,
    ) -> None:
        self.path = Path(path)
        if not create and not self.path.is_file():
            raise FileNotFoundError(f"no session store at {self.path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.compress = compress
        self._before_commit = before_commit
        self._lock = threading.Lock()
        self._conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        self._conn.row_factory = sqlite3.Row
        try:
            version = self._conn.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise ValueError(f"{self.path} has schema version {version}; this code reads {SCHEMA_VERSION}")
            mode = self._conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode != "wal":
                raise sqlite3.OperationalError(f"could not switch {self.path} to WAL mode (got {mode})")
            self._conn.execute("PRAGMA synchronous=FULL")
            self._conn.execute("PRAGMA foreign_keys=ON")
            if version == 0:
                self._conn.executescript(f"BEGIN; {_SCHEMA} PRAGMA user_version={SCHEMA_VERSION}; COMMIT;")
            else:
                for old in range(version, SCHEMA_VERSION):
                    self._conn.executescript(f"BEGIN; {_MIGRATIONS[old]} PRAGMA user_version={old + 1}; COMMIT;")
        except sqlite3.DatabaseError as error:
            self._conn.close()
            raise ValueError(f"{self.path} is not a usable session store: {error}") from None

    def close(self) -> None:
        """Close the connection (the file stays consistent whether or not this is called)."""
        with self._lock:
            self._conn.close()

    def __enter__(self) -> "SessionStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sessions --------------------------------------------------------------------------------------

    def create_session(self, info: SessionInfo) -> int:
        """Insert a session row and return its id; fills ``git_commit`` from the running code if None."""
        if not isinstance(info, SessionInfo):
            raise ValueError(f"info must be a SessionInfo, got {type(info).__name__}")
        query_points = None if info.query_points is None else pack_arrays({"query_points": info.query_points})
        with self._lock:
            cursor = self._conn.execute(
                "INSERT INTO sessions (created_s, updated_s, scene, settings, seed, robot_backend, code_version,"
                " git_commit, query_points) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (info.created_s, info.created_s, info.scene, json.dumps(info.settings, allow_nan=False),
                 int(info.seed), info.robot_backend, info.code_version,
                 info.git_commit if info.git_commit is not None else code_git_commit(), query_points),
            )
            assert cursor.lastrowid is not None
            return int(cursor.lastrowid)

    def session(self, session_id: int) -> StoredSession:
        """The session row ``session_id``; SessionNotFoundError if there is none."""
        with self._lock:
            row = self._conn.execute("SELECT * FROM sessions WHERE id = ?", (session_id,)).fetchone()
        if row is None:
            raise SessionNotFoundError(f"no session {session_id} in {self.path}")
        return self._stored_session(row)

    def sessions(self) -> list[StoredSession]:
        """All sessions, oldest first."""
        with self._lock:
            rows = self._conn.execute("SELECT * FROM sessions ORDER BY id").fetchall()
        return [self._stored_session(row) for row in rows]

    @staticmethod
    def _stored_session(row: sqlite3.Row) -> StoredSession:
        query_points = None if row["query_points"] is None else unpack_arrays(row["query_points"])["query_points"]
        info = SessionInfo(
            scene=row["scene"], settings=json.loads(row["settings"]), seed=row["seed"],
            robot_backend=row["robot_backend"], query_points=query_points, code_version=row["code_version"],
            git_commit=row["git_commit"], created_s=row["created_s"],
        )
        return StoredSession(id=row["id"], info=info, n_steps=row["n_steps"], updated_s=row["updated_s"])

    # -- steps -----------------------------------------------------------------------------------------

    def append_step(self, session_id: int, record: StepRecord) -> None:
        """Write ``record`` as the next step of ``session_id``, atomically.

        Raises (and writes nothing):
            SessionNotFoundError: no such session.
            StepOrderError: ``record.index`` is not the session's step count (duplicate or gap).
            ValueError: ``record`` does not fit the session (N differs from its query points).
        """
        if not isinstance(record, StepRecord):
            raise ValueError(f"record must be a StepRecord, got {type(record).__name__}")
        record = dataclasses.replace(record)  # re-validate: its arrays may have been changed in place since
        stored = self.session(session_id)
        query_points = stored.info.query_points
        if query_points is not None and record.probabilities.shape[1] != len(query_points):
            raise ValueError(
                f"record has {record.probabilities.shape[1]} query points, session {session_id} has {len(query_points)}"
            )
        row = step_row(record, compress=self.compress)
        columns = ", ".join(("session_id", *row))
        placeholders = ", ".join("?" * (len(row) + 1))
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                n_steps = self._conn.execute("SELECT n_steps FROM sessions WHERE id = ?", (session_id,)).fetchone()[0]
                if record.index != n_steps:
                    raise StepOrderError(
                        f"session {session_id} has {n_steps} steps, so the next step index is {n_steps}; "
                        f"got {record.index}"
                    )
                self._conn.execute(f"INSERT INTO steps ({columns}) VALUES ({placeholders})",
                                   (session_id, *row.values()))
                self._conn.execute("UPDATE sessions SET n_steps = ?, updated_s = ? WHERE id = ?",
                                   (n_steps + 1, time.time(), session_id))
                if self._before_commit is not None:
                    self._before_commit()
                self._conn.execute("COMMIT")
            except BaseException:
                if self._conn.in_transaction:
                    self._conn.execute("ROLLBACK")
                raise

    def step(self, session_id: int, index: int) -> StepRecord:
        """Step ``index`` of ``session_id``; StepNotFoundError (or SessionNotFoundError) if missing."""
        with self._lock:
            row = self._conn.execute(
                f"SELECT {', '.join(_STEP_COLUMNS)} FROM steps WHERE session_id = ? AND step_index = ?",
                (session_id, index),
            ).fetchone()
        if row is None:
            self.session(session_id)
            raise StepNotFoundError(f"session {session_id} has no step {index}")
        return record_from_row(dict(row))

    def last_step(self, session_id: int) -> StepRecord | None:
        """The last committed step of ``session_id`` (what a resumed run continues from), or None."""
        n_steps = self.session(session_id).n_steps
        return self.step(session_id, n_steps - 1) if n_steps else None

    def steps(self, session_id: int) -> Iterator[StepRecord]:
        """The session's steps in order, decoded one at a time (a 30 x 30 step is several MB)."""
        for index in range(self.session(session_id).n_steps):
            yield self.step(session_id, index)

    def step_summaries(self, session_id: int) -> list[StepSummary]:
        """One :class:`StepSummary` per step, without decoding any array (except for rows written before
        schema 3, whose details are decoded from their arrays)."""
        self.session(session_id)
        with self._lock:
            rows = self._conn.execute(
                f"SELECT {', '.join(_SUMMARY_COLUMNS)}, details, length(arrays) + length(sbhm) AS stored_bytes"
                " FROM steps WHERE session_id = ? ORDER BY step_index",
                (session_id,),
            ).fetchall()
        return [
            StepSummary(
                details=json.loads(row["details"]) if row["details"] is not None else
                step_details(self.step(session_id, row["step_index"])),
                index=row["step_index"], created_s=row["created_s"], acquisition_index=row["acquisition_index"],
                n_points=row["n_points"], n_candidates=row["n_candidates"],
                decisions=tuple(f"{d['gate']}:{d['kind']}" for d in json.loads(row["decisions"])),
                decision_log=tuple(json.loads(row["decisions"])),
                seconds=float(sum(json.loads(row["timings"]).values())), auprc=row["auprc"],
                discs_left=row["discs_left"], incision_accuracy=row["incision_accuracy"],
                stored_bytes=row["stored_bytes"],
            )
            for row in rows
        ]

    def export(self, session_id: int, directory: str | Path) -> list[Path]:
        """Write ``session.json`` (+ ``session.npz`` with the query points) and, per step,
        ``step_NNNN.npz`` (every array; the SBHM state under ``sbhm.<key>``) and ``step_NNNN.json``
        (everything else) into ``directory``.

        Refuses (FileExistsError, nothing written) a directory that exists and is not empty.
        Returns the written paths.
        """
        stored = self.session(session_id)
        directory = Path(directory)
        if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
            raise FileExistsError(f"export directory {directory} exists and is not an empty directory")
        directory.mkdir(parents=True, exist_ok=True)
        written = [directory / "session.json"]
        written[0].write_text(json.dumps(session_json(stored), indent=2, allow_nan=False))
        if stored.info.query_points is not None:
            written.append(directory / "session.npz")
            np.savez_compressed(written[-1], query_points=stored.info.query_points)
        for record in self.steps(session_id):
            stem = directory / f"step_{record.index:04d}"
            arrays = step_arrays(record)
            arrays.update({f"sbhm.{key}": value for key, value in state_arrays(record.sbhm_state).items()})
            np.savez_compressed(stem.with_suffix(".npz"), **arrays)  # type: ignore[arg-type]
            stem.with_suffix(".json").write_text(json.dumps(step_json(record), indent=2, allow_nan=False))
            written += [stem.with_suffix(".npz"), stem.with_suffix(".json")]
        return written


def session_json(stored: StoredSession) -> dict[str, Any]:
    """Plain-JSON form of a session row (query points as a count; they are in ``session.npz``)."""
    info = stored.info
    return {
        "id": stored.id, "scene": info.scene, "settings": info.settings, "seed": info.seed,
        "robot_backend": info.robot_backend, "code_version": info.code_version, "git_commit": info.git_commit,
        "created_s": info.created_s, "updated_s": stored.updated_s, "n_steps": stored.n_steps,
        "n_query_points": None if info.query_points is None else int(len(info.query_points)),
    }


def step_json(record: StepRecord) -> dict[str, Any]:
    """Plain-JSON form of a step's non-array fields (the arrays go to the step's npz), the retraction and
    incision under explicit names (:func:`~bro_console.store.codec.step_details`)."""
    return {
        "step": record.index, "created_s": record.created_s, **step_details(record),
        "n_points": int(len(record.cloud)), "n_candidates": int(len(record.proposal.incision_indices)),
        "decisions": [d.to_json() for d in record.decisions], "timings_s": record.timings_s,
        "seconds": record.total_seconds, "driver_state": record.driver_state,
        "metrics": {"auprc": record.metrics.auprc, "discs_left": record.metrics.discs_left,
                    "incision_accuracy": record.metrics.incision_accuracy,
                    "incision_accuracy_any_disc": record.metrics.incision_accuracy_any_disc},
        "acquisition": record.acquisition,
        "rng_state": record.rng_state,
    }
