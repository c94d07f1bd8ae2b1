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
import shutil
import sqlite3
import tempfile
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
    CorruptBlobError,
    pack_arrays,
    step_details,
    record_from_row,
    state_arrays,
    step_arrays,
    step_row,
    unpack_arrays,
)
from bro_console.untrusted import UntrustedInputError, parse_json

SCHEMA_VERSION = 3
"""1: the first schema. 2: ``steps.incision_accuracy_any_disc`` and ``steps.acquisition``. 3: ``steps.details``
(JSON: the planned and executed retraction, the proposed and executed incision, the next proposal).
An older file is never migrated when it is opened: read-only it reads as it is (its missing columns read NULL,
details then decoded from the step's arrays); ``bro-console sessions migrate`` upgrades it after a backup."""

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


MAX_TEXT_BYTES = 4 * 2**20
"""Largest text column read from a store (settings, decisions, timings, states, details: a few kB each);
checked by SQLite (``length``) before the value is fetched."""

MAX_BLOB_BYTES = 512 * 2**20
"""Largest stored array blob fetched from a store (a 30 x 30 grid's step is 6.8 MB)."""

_TEXT_COLUMNS = frozenset({"scene", "settings", "robot_backend", "code_version", "git_commit", "decisions",
                           "timings", "driver_state", "rng_state", "acquisition", "details"})
_BLOB_COLUMNS = frozenset({"query_points", "arrays", "sbhm"})
_SESSION_COLUMNS = ("id", "created_s", "updated_s", "scene", "settings", "seed", "robot_backend", "code_version",
                    "git_commit", "query_points", "n_steps")
_ADDED_COLUMNS = {2: ("incision_accuracy_any_disc", "acquisition"), 3: ("details",)}
"""Columns of ``steps`` added by each schema version (a file of an older version reads them as NULL)."""

SQLITE_MAGIC = b"SQLite format 3\0"


class CorruptRowError(ValueError):
    """A stored row could not be decoded: a value of the wrong type or shape, or too large."""


def _file_uri(path: Path) -> str:
    """A read-only SQLite URI for ``path`` that writes nothing beside it.

    Without a ``-wal`` file beside it the file is opened ``immutable`` (no lock, no ``-shm``/``-wal`` created);
    with one (a writer has it open, or crashed before a checkpoint) it is opened ``mode=ro``, which reads the
    committed steps in that WAL through the writer's own ``-shm``.
    """
    mode = "mode=ro" if Path(f"{path}-wal").exists() else "immutable=1"
    return f"{path.resolve().as_uri().replace('file://', 'file:', 1)}?{mode}"


def _check_schema(conn: sqlite3.Connection, path: Path, version: int, *, read_only: bool) -> frozenset[str]:
    """Check that ``conn`` holds a session store of schema ``version``; returns the columns of ``steps``.

    Raises ValueError (one line naming the file and what is wrong) before any row is read.
    """
    if not 0 <= version <= SCHEMA_VERSION:
        raise ValueError(f"{path} has schema version {version}; this code reads 1..{SCHEMA_VERSION}")
    tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if version == 0:
        if read_only or tables:
            raise ValueError(f"{path} is not a session store (user_version 0; tables: "
                             f"{', '.join(sorted(tables)) or 'none'})")
        return frozenset(_STEP_COLUMNS)
    if not read_only and version < SCHEMA_VERSION:
        raise ValueError(f"{path} has the older schema version {version}; upgrade it with "
                         f"bro-console sessions migrate {path} (keeps a backup)")
    if missing := sorted({"sessions", "steps"} - tables):
        raise ValueError(f"{path} (schema version {version}) has no table {', '.join(missing)}")
    step_columns = frozenset(row[1] for row in conn.execute("PRAGMA table_info(steps)"))
    session_columns = frozenset(row[1] for row in conn.execute("PRAGMA table_info(sessions)"))
    added = {c for v, names in _ADDED_COLUMNS.items() if v > version for c in names}
    wanted = {"steps": set(_STEP_COLUMNS) - added, "sessions": set(_SESSION_COLUMNS)}
    for table, columns in (("steps", step_columns), ("sessions", session_columns)):
        if missing := sorted(wanted[table] - columns):
            raise ValueError(f"{path} (schema version {version}): table {table} lacks column(s) {', '.join(missing)}")
    return step_columns


def _checked_open(path: Path, *, read_only: bool) -> tuple[sqlite3.Connection, int, frozenset[str]]:
    """Connect to ``path`` and check its header, version and schema (see :func:`_check_schema`)."""
    if path.exists():
        with path.open("rb") as file:
            head = file.read(len(SQLITE_MAGIC))
        if head and head != SQLITE_MAGIC:
            raise ValueError(f"{path} is not a usable session store: not a SQLite file")
    target = _file_uri(path) if read_only else str(path)
    conn = sqlite3.connect(target, uri=read_only, timeout=30.0, isolation_level=None, check_same_thread=False)
    conn.row_factory = sqlite3.Row
    try:
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        columns = _check_schema(conn, path, version, read_only=read_only)
    except sqlite3.DatabaseError as error:
        conn.close()
        raise ValueError(f"{path} is not a usable session store: {error}") from None
    except ValueError:
        conn.close()
        raise
    return conn, version, columns


def _bounded(column: str, present: frozenset[str]) -> str:
    """SELECT expression of ``column``: NULL if the file's schema lacks it; a text or blob column only when
    SQLite says it is within its limit (``<column>__bytes`` then gives its length, checked by the caller)."""
    if column not in present:
        return f"NULL AS {column}, 0 AS {column}__bytes"
    if column in _TEXT_COLUMNS or column in _BLOB_COLUMNS:
        limit = MAX_TEXT_BYTES if column in _TEXT_COLUMNS else MAX_BLOB_BYTES
        return (f"CASE WHEN length({column}) <= {limit} THEN {column} END AS {column}, "
                f"coalesce(length({column}), 0) AS {column}__bytes")
    return f"{column}, 0 AS {column}__bytes"


def _row_values(row: sqlite3.Row, what: str) -> dict[str, Any]:
    """The values of a row selected with :func:`_bounded`; CorruptRowError if a value was over its limit."""
    values = dict(row)
    for column in [c for c in values if c.endswith("__bytes")]:
        size, name = values.pop(column), column.removesuffix("__bytes")
        limit = MAX_TEXT_BYTES if name in _TEXT_COLUMNS else MAX_BLOB_BYTES
        if size > limit:
            raise CorruptRowError(f"{what}: {name} is {size} bytes; the limit is {limit}")
    return values


_MALFORMED = (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError)
"""What decoding a row of the wrong types or shapes raises (turned into a CorruptRowError)."""


def migrate_store(path: str | Path) -> tuple[int, Path | None]:
    """Upgrade the session store ``path`` to :data:`SCHEMA_VERSION`, after copying it to a backup.

    The backup ``<path>.v<old>.bak`` is a consistent copy (SQLite's backup API, committed WAL steps included)
    and must not exist yet. Returns (the old version, the backup path), or (version, None) when the file is
    already current (nothing written). ValueError (nothing written) for a file that is not a session store.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no session store at {path}")
    reader, version, _ = _checked_open(path, read_only=True)
    if version == SCHEMA_VERSION:
        reader.close()
        return version, None
    backup = path.with_name(f"{path.name}.v{version}.bak")
    if backup.exists():
        reader.close()
        raise FileExistsError(f"backup {backup} exists; move it away first")
    target = sqlite3.connect(backup)
    try:
        reader.backup(target)
    finally:
        target.close()
        reader.close()
    conn = sqlite3.connect(path, timeout=30.0, isolation_level=None)
    try:
        for old in range(version, SCHEMA_VERSION):
            conn.executescript(f"BEGIN; {_MIGRATIONS[old]} PRAGMA user_version={old + 1}; COMMIT;")
    finally:
        conn.close()
    return version, backup


class SessionStore:
    """Sessions and their steps in one SQLite file.

    Args:
        path: the database file; created (with its schema) unless ``create`` is False.
        create: False to refuse a missing file (FileNotFoundError) instead of creating one.
        read_only: open for reading only (``sessions list/show/export``): nothing is ever written to or beside
            the file, and a file of an older schema is read as it is (its missing columns read NULL).
            A writable store refuses an older schema: :func:`migrate_store` upgrades it, with a backup.
        compress: store arrays with ``np.savez_compressed`` (True) or ``np.savez`` (False, the default):
            the SBHM precision and Sigma_f are full-entropy float64 that deflate only to about 0.88 of
            their size, at 8x the write time (30 x 30 grid: 6.8 vs 7.7 MB, 860 vs 110 ms per step; see
            ``benchmarks/bench_store.py``). Either way the round trip is bit-exact.
        before_commit: fault-injection hook for tests, called inside the step transaction just before
            COMMIT (e.g. to kill the process there).

    Every file is checked before a row is read: the SQLite header, ``user_version``, the tables and their
    columns (ValueError, one line). Text and blob values over :data:`MAX_TEXT_BYTES` / :data:`MAX_BLOB_BYTES`
    are refused before they are fetched, and a value of the wrong type or shape is a :class:`CorruptRowError`.

    Thread-safe: one connection guarded by a lock. Open one store per process.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        create: bool = True,
        read_only: bool = False,
        compress: bool = False,
        before_commit: Callable[[], None] | None = None,
    ) -> None:
        self.path = Path(path)
        self.read_only = read_only
        if (read_only or not create) and not self.path.is_file():
            raise FileNotFoundError(f"no session store at {self.path}")
        if not read_only:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self.compress = compress
        self._before_commit = before_commit
        self._lock = threading.Lock()
        self._conn, version, self._step_columns = _checked_open(self.path, read_only=read_only)
        if read_only:
            return
        try:
            mode = self._conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode != "wal":
                raise sqlite3.OperationalError(f"could not switch {self.path} to WAL mode (got {mode})")
            self._conn.execute("PRAGMA synchronous=FULL")
            self._conn.execute("PRAGMA foreign_keys=ON")
            if version == 0:
                self._conn.executescript(f"BEGIN; {_SCHEMA} PRAGMA user_version={SCHEMA_VERSION}; COMMIT;")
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

    def _session_select(self) -> str:
        present = frozenset(_SESSION_COLUMNS)
        return f"SELECT {', '.join(_bounded(c, present) for c in _SESSION_COLUMNS)} FROM sessions"

    def session(self, session_id: int) -> StoredSession:
        """The session row ``session_id``; SessionNotFoundError if there is none."""
        with self._lock:
            row = self._conn.execute(f"{self._session_select()} WHERE id = ?", (session_id,)).fetchone()
        if row is None:
            raise SessionNotFoundError(f"no session {session_id} in {self.path}")
        return self._stored_session(row)

    def sessions(self) -> list[StoredSession]:
        """All sessions, oldest first."""
        with self._lock:
            rows = self._conn.execute(f"{self._session_select()} ORDER BY id").fetchall()
        return [self._stored_session(row) for row in rows]

    def _stored_session(self, row: sqlite3.Row) -> StoredSession:
        what = f"{self.path}: session {row['id']!r}"
        values = _row_values(row, what)
        try:
            query_points = (None if values["query_points"] is None
                            else unpack_arrays(values["query_points"])["query_points"])
            info = SessionInfo(
                scene=values["scene"], settings=parse_json(values["settings"], f"{what} settings"),
                seed=values["seed"], robot_backend=values["robot_backend"], query_points=query_points,
                code_version=values["code_version"], git_commit=_optional_text(values["git_commit"]),
                created_s=float(values["created_s"]),
            )
            return StoredSession(id=int(values["id"]), info=info, n_steps=_count(values["n_steps"]),
                                 updated_s=float(values["updated_s"]))
        except _MALFORMED as error:
            raise _malformed(what, error) from None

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
        present = self._step_columns
        with self._lock:
            row = self._conn.execute(
                f"SELECT {', '.join(_bounded(c, present) for c in _STEP_COLUMNS)} FROM steps"
                " WHERE session_id = ? AND step_index = ?",
                (session_id, index),
            ).fetchone()
        if row is None:
            self.session(session_id)
            raise StepNotFoundError(f"session {session_id} has no step {index}")
        what = f"{self.path}: session {session_id} step {index}"
        values = _row_values(row, what)
        try:
            return record_from_row(values, what)
        except _MALFORMED as error:
            raise _malformed(what, error) from None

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
        present = self._step_columns
        columns = ", ".join(_bounded(c, present) for c in (*_SUMMARY_COLUMNS, "details"))
        stored = "length(arrays) + length(sbhm)"
        with self._lock:
            rows = self._conn.execute(
                f"SELECT {columns}, {stored} AS stored_bytes FROM steps WHERE session_id = ? ORDER BY step_index",
                (session_id,),
            ).fetchall()
        return [self._summary(session_id, row) for row in rows]

    def _summary(self, session_id: int, row: sqlite3.Row) -> StepSummary:
        what = f"{self.path}: session {session_id} step {row['step_index']!r}"
        values = _row_values(row, what)
        try:
            decisions = parse_json(values["decisions"], f"{what} decisions")
            timings = parse_json(values["timings"], f"{what} timings")
            details = (parse_json(values["details"], f"{what} details") if values["details"] is not None
                       else step_details(self.step(session_id, values["step_index"])))
            if not isinstance(details, dict) or not isinstance(decisions, list) or not isinstance(timings, dict):
                raise TypeError("details and timings must be JSON objects, decisions a JSON list")
            return StepSummary(
                details=details, index=_count(values["step_index"]), created_s=float(values["created_s"]),
                acquisition_index=values["acquisition_index"], n_points=_count(values["n_points"]),
                n_candidates=_count(values["n_candidates"]),
                decisions=tuple(f"{d['gate']}:{d['kind']}" for d in decisions), decision_log=tuple(decisions),
                seconds=float(sum(float(t) for t in timings.values())), auprc=values["auprc"],
                discs_left=values["discs_left"], incision_accuracy=values["incision_accuracy"],
                stored_bytes=_count(values["stored_bytes"]),
            )
        except _MALFORMED as error:
            raise _malformed(what, error) from None

    def export(self, session_id: int, directory: str | Path) -> list[Path]:
        """Write ``session.json`` (+ ``session.npz`` with the query points) and, per step,
        ``step_NNNN.npz`` (every array; the SBHM state under ``sbhm.<key>``) and ``step_NNNN.json``
        (everything else) into ``directory``.

        Everything is written into a temporary folder beside ``directory``, which is moved into place only
        once every step has been written: a failure (a corrupt step, a full disk) leaves nothing behind.
        Refuses (FileExistsError, nothing written) a directory that exists and is not empty.
        Returns the written paths.
        """
        stored = self.session(session_id)
        directory = Path(directory)
        if directory.exists() and (not directory.is_dir() or any(directory.iterdir())):
            raise FileExistsError(f"export directory {directory} exists and is not an empty directory")
        directory.parent.mkdir(parents=True, exist_ok=True)
        partial = Path(tempfile.mkdtemp(prefix=f".{directory.name}.partial-", dir=directory.parent))
        try:
            names = self._export_into(stored, partial)
            if directory.exists():
                directory.rmdir()  # empty (checked above); os.rename needs it gone
            partial.rename(directory)
        except BaseException:
            shutil.rmtree(partial, ignore_errors=True)
            raise
        return [directory / name for name in names]

    def _export_into(self, stored: StoredSession, folder: Path) -> list[str]:
        """Write the export of ``stored`` into the (empty) ``folder``; the file names written."""
        names = ["session.json"]
        (folder / names[0]).write_text(json.dumps(session_json(stored), indent=2, allow_nan=False))
        if stored.info.query_points is not None:
            names.append("session.npz")
            np.savez_compressed(folder / names[-1], query_points=stored.info.query_points)
        for record in self.steps(stored.id):
            stem = f"step_{record.index:04d}"
            arrays = step_arrays(record)
            arrays.update({f"sbhm.{key}": value for key, value in state_arrays(record.sbhm_state).items()})
            np.savez_compressed(folder / f"{stem}.npz", **arrays)  # type: ignore[arg-type]
            (folder / f"{stem}.json").write_text(json.dumps(step_json(record), indent=2, allow_nan=False))
            names += [f"{stem}.npz", f"{stem}.json"]
        return names


def _count(value: Any) -> int:
    """A stored count or index: an integer >= 0 (TypeError otherwise)."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise TypeError(f"expected an integer >= 0, got {value!r}")
    return value


def _optional_text(value: Any) -> str | None:
    if value is not None and not isinstance(value, str):
        raise TypeError(f"expected text, got {type(value).__name__}")
    return value


def _malformed(what: str, error: BaseException) -> CorruptRowError:
    """The error for row ``what`` that could not be decoded because of ``error``, as one short line."""
    if isinstance(error, (UntrustedInputError, CorruptBlobError)):  # these already name what they read
        return CorruptRowError(str(error) if isinstance(error, UntrustedInputError) else f"{what}: {error}")
    text = " ".join(str(error).split())[:200]
    kind = f"{type(error).__name__}: " if isinstance(error, (KeyError, IndexError, TypeError)) else ""
    return CorruptRowError(f"{what} is malformed: {kind}{text}")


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
