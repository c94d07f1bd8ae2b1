"""A session file from elsewhere cannot hurt the tool (issue 24, section 4): ``sessions list/show/export``
read it without writing anything, refuse what they cannot read with one line and exit code 2, bound the
memory a file can make them use, and print its text with control characters escaped. The last test fuzzes
them with mutated copies of a valid file."""

from __future__ import annotations

import contextlib
import functools
import io
import json
import shutil
import sqlite3
import struct
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest
from fuzzing import CONTROL, byte_mutations, fuzz, json_mutation, snapshot, wrong_values
from store_factory import make_info, make_record

from bro_console import cli
from bro_console.cli import main
from bro_console.store import SessionStore


class Refused(Exception):
    """The command exited with code 2 (its one-line message is the exception's)."""


def make_db(path: Path, n_steps: int = 2) -> Path:
    store = SessionStore(path)
    session_id = store.create_session(make_info(n_side=3))
    for index in range(n_steps):
        store.append_step(session_id, make_record(index, n_side=3))
    store.close()
    for extra in (Path(f"{path}-wal"), Path(f"{path}-shm")):
        assert not extra.exists()  # closed cleanly: everything is in the file itself
    return path


def sessions(*args: str) -> tuple[int, str, str]:
    """``bro-console sessions ARGS`` in this process: (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["sessions", *args])
    return code, out.getvalue(), err.getvalue()


def refused(*args: str) -> str:
    """Run ``sessions ARGS``, check exit code 2 and one stderr line; that line."""
    code, out, err = sessions(*args)
    assert code == 2, (code, out, err)
    assert err.count("\n") == 1 and err.startswith("bro-console sessions: "), err
    return err


def edit(path: Path, *statements: str, params: tuple = ()) -> None:
    """Change the file with a writable connection of the test's own (as another program would)."""
    conn = sqlite3.connect(path)
    for statement in statements:
        conn.execute(statement, params if "?" in statement else ())
    conn.commit()
    conn.close()


@pytest.fixture
def db(tmp_path) -> Path:
    """A valid session file (1 session, 2 steps) in ``tmp_path / "in"``."""
    (tmp_path / "in").mkdir()
    return make_db(tmp_path / "in" / "s.db")


def test_a_foreign_sqlite_file_is_refused_and_left_exactly_as_it_was(tmp_path):
    path = tmp_path / "other.db"
    edit(path, "CREATE TABLE sessions (name TEXT)", "INSERT INTO sessions VALUES ('x')")
    before = snapshot(tmp_path)
    for action in (("list",), ("show", "last"), ("export", "last", str(tmp_path / "out"))):
        assert "not a session store" in refused(action[0], str(path), *action[1:])
    assert snapshot(tmp_path) == before  # no -wal/-shm, no schema added, no export folder


@pytest.mark.parametrize("statement, message", [
    ("PRAGMA user_version = -3", "schema version -3"),
    ("PRAGMA user_version = 99", "schema version 99"),
    ("ALTER TABLE steps DROP COLUMN timings", "lacks column(s) timings"),
    ("UPDATE sessions SET settings = 'not json {'", "settings is not JSON"),
    ("UPDATE sessions SET settings = '[1, 2]'", "settings must be a dict"),
    ("UPDATE sessions SET n_steps = 'many'", "expected an integer"),
])
def test_a_wrong_version_or_schema_or_value_is_one_line_naming_it(db, statement, message):
    edit(db, statement)
    before = snapshot(db.parent)
    assert message in refused("show", str(db), "1")
    assert snapshot(db.parent) == before


def _refused_with_peak(*args: str) -> tuple[str, int]:
    """``refused(*args)`` and the peak of Python's traced memory while it ran (bytes)."""
    tracemalloc.start()
    try:
        return refused(*args), tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_huge_settings_are_refused_before_they_are_fetched(db, tmp_path):
    edit(db, "UPDATE sessions SET settings = ?", params=('{"a": "' + "x" * (5 * 2**20) + '"}',))
    message, peak = _refused_with_peak("export", str(db), "1", str(tmp_path / "out"))
    assert "settings is 5242889 bytes; the limit is 4194304" in message
    assert peak < 2e6  # the 5 MB value never reached Python
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]


def _bomb(n_bytes: int) -> bytes:
    """A real zip bomb: an npz whose one member, a .npy of ``n_bytes`` zeros with true sizes and CRC in its
    headers, deflates to about n_bytes / 1000."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "|u1", "fortran_order": False, "shape": (n_bytes,)})
    compressor, zeros = zlib.compressobj(9, zlib.DEFLATED, -15), bytes(2**20)
    chunks, crc = [compressor.compress(header.getvalue())], zlib.crc32(header.getvalue())
    for _ in range(n_bytes // len(zeros)):
        chunks.append(compressor.compress(zeros))
        crc = zlib.crc32(zeros, crc)
    data = b"".join([*chunks, compressor.flush()])
    name, size = b"cloud.npy", len(header.getvalue()) + n_bytes
    local = struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, 0, 8, 0, 0, crc, len(data), size, len(name), 0) + name
    central = struct.pack("<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, 8, 0, 0, crc, len(data), size, len(name),
                          0, 0, 0, 0, 0, 0) + name
    end = struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, 1, 1, len(central), len(local) + len(data), 0)
    return local + data + central + end


def test_a_decompression_bomb_is_refused_before_it_is_inflated(db, tmp_path):
    bomb = _bomb(600 * 2**20)
    assert len(bomb) < 1.2e6
    with zipfile.ZipFile(io.BytesIO(bomb)) as archive:
        assert archive.infolist()[0].file_size > 600 * 2**20  # a real bomb: it would inflate to 600 MB
    edit(db, "UPDATE steps SET arrays = ? WHERE step_index = 1", params=(bomb,))
    message, peak = _refused_with_peak("export", str(db), "1", str(tmp_path / "out"))
    assert "declares 629145728 bytes; the limit is 536870912" in message
    assert peak < 50e6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]  # step 0 was written, then all removed


@pytest.mark.parametrize("fmt, out", [("folder", "out"), ("mcap", "out.mcap")])
def test_an_export_that_fails_part_way_leaves_nothing(db, tmp_path, fmt, out):
    edit(db, "UPDATE steps SET sbhm = x'00112233' WHERE step_index = 1")
    assert "stored array blob is corrupt" in refused("export", str(db), "1", str(tmp_path / out), "--format", fmt)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]
    code, _, _ = sessions("export", str(db), "1", str(tmp_path / "empty"))  # an empty folder given stays usable
    assert code == 2


def test_text_from_the_file_is_printed_with_control_characters_escaped(db):
    edit(db, "UPDATE sessions SET scene = ?, code_version = ?", params=(f"box{CONTROL}", CONTROL))
    edit(db, "UPDATE steps SET decisions = ?",
         params=(json.dumps([{"gate": f"incision{CONTROL}", "kind": "approve", "source": "x", "time_s": 0.0}]),))
    for args in (("list",), ("show", "1"), ("show", "1", "--json"), ("list", "--json")):
        code, out, err = sessions(args[0], str(db), *args[1:])
        assert code == 0, err
        assert "\x1b" not in out and "\x07" not in out and "\r" not in out and "\u202e" not in out
        assert "pwned" in out  # the text is shown, escaped
    assert "box\\x1b]0;pwned\\x07" in sessions("list", str(db))[1]


def test_an_old_file_is_read_as_it_is_and_migrated_only_on_request(tmp_path):
    path = tmp_path / "old.db"
    shutil.copy(Path(__file__).parent / "data" / "v1_session.db", path)
    before = snapshot(tmp_path)
    code, out, err = sessions("show", str(path), "last")
    assert code == 0 and "step" in out, err
    assert snapshot(tmp_path) == before
    code, out, _ = sessions("migrate", str(path))
    assert code == 0 and "from schema version 1 to 3" in out and (tmp_path / "old.db.v1.bak").is_file()
    assert "already has schema version 3" in sessions("migrate", str(path))[1]


# ---- fuzz ---------------------------------------------------------------------------------------------

_TEXT_COLUMNS = {"sessions": ("settings", "scene", "code_version", "git_commit"),
                 "steps": ("decisions", "timings", "driver_state", "rng_state", "details")}
_BLOB_COLUMNS = {"sessions": ("query_points",), "steps": ("arrays", "sbhm")}


def _mutate(valid: Path, target: Path, rng: np.random.Generator) -> str:
    """Write a mutated copy of ``valid`` to ``target``; what was mutated."""
    shutil.copy(valid, target)
    kind = int(rng.integers(5))
    if kind == 0:
        description, data = byte_mutations(valid.read_bytes(), rng)
        target.write_bytes(data)
        return f"file {description}"
    conn = sqlite3.connect(target)
    try:
        if kind == 1:
            table = ("sessions", "steps")[int(rng.integers(2))]
            column = _TEXT_COLUMNS[table][int(rng.integers(len(_TEXT_COLUMNS[table])))]
            (text,) = conn.execute(f"SELECT {column} FROM {table} LIMIT 1").fetchone()
            try:
                description, mutated = json_mutation(json.loads(text), rng)
            except (TypeError, ValueError):  # scene, code version: not JSON
                description, mutated = "control characters", f"{text}{CONTROL}"
            conn.execute(f"UPDATE {table} SET {column} = ?", (mutated,))
            return f"{table}.{column} {description}"
        if kind == 2:
            table = ("sessions", "steps")[int(rng.integers(2))]
            column = _BLOB_COLUMNS[table][int(rng.integers(len(_BLOB_COLUMNS[table])))]
            (blob,) = conn.execute(f"SELECT {column} FROM {table} LIMIT 1").fetchone()
            description, mutated_blob = byte_mutations(blob, rng, hot=512)
            conn.execute(f"UPDATE {table} SET {column} = ?", (mutated_blob,))
            return f"{table}.{column} {description}"
        if kind == 3:
            table = ("sessions", "steps")[int(rng.integers(2))]
            columns = [row[1] for row in conn.execute(f"PRAGMA table_info({table})")]
            column = columns[int(rng.integers(len(columns)))]
            value = wrong_values(rng)
            stored = value if isinstance(value, (int, float, str)) or value is None else json.dumps(value)
            if isinstance(stored, int) and abs(stored) >= 2**63:
                stored = str(stored)
            try:
                conn.execute(f"UPDATE {table} SET {column} = ?", (stored,))
            except sqlite3.IntegrityError:  # the schema itself refuses it (NOT NULL, INTEGER PRIMARY KEY)
                return f"{table}.{column} unchanged: SQLite refuses {stored!r:.40}"
            return f"{table}.{column} = {stored!r:.40}"
        version = int(rng.integers(-5, 10))
        conn.execute(f"PRAGMA user_version = {version}")
        return f"user_version {version}"
    finally:
        conn.commit()
        conn.close()


N_CASES = 100


def test_fuzz_session_files(tmp_path, monkeypatch):
    """Mutated session files: every action exits 0 or 2 (one line), writes nothing beside the file, leaves no
    export behind when it refuses, and peaks under 64 MB of Python allocations."""
    monkeypatch.setattr(cli, "build_parser", functools.cache(cli.build_parser))  # one parser for every case
    valid = make_db(tmp_path / "valid.db")
    work, out_parent = tmp_path / "work", tmp_path / "exports"
    work.mkdir()
    out_parent.mkdir()
    rng = np.random.default_rng(2024)
    actions = (("list",), ("list", "--json"), ("show", "last"), ("show", "1", "--json"), ("export", "1"),
               ("export", "1", "--format", "mcap"))

    def arguments(db: Path, action: tuple[str, ...]) -> tuple[str, ...]:
        if action[0] != "export":
            return (action[0], str(db), *action[1:])
        return (action[0], str(db), action[1], str(out_parent / ("out.mcap" if "mcap" in action else "out")),
                *action[2:])

    def clear_exports() -> list[str]:
        leftovers = sorted(p.name for p in out_parent.iterdir())
        for path in out_parent.iterdir():
            shutil.rmtree(path) if path.is_dir() else path.unlink()
        return leftovers

    for action in actions:  # every action works on the valid file (and its imports are loaded before timing)
        assert sessions(*arguments(valid, action))[0] == 0
        clear_exports()

    def cases():
        for number in range(N_CASES):
            target = work / f"case{number}.db"
            description = _mutate(valid, target, rng)
            action = actions[int(rng.integers(len(actions)))]

            def call(target=target, action=action):
                code, _, err = sessions(*arguments(target, action))
                leftovers = clear_exports()
                if code == 2:
                    assert leftovers == [], f"a refused export left {leftovers}"
                    raise Refused(err.strip())
                assert code == 0, f"exit {code}: {err.strip()}"

            yield f"case {number} ({' '.join(action)}; {description})", call
            target.unlink()

    result = fuzz("session DB", cases(), Refused, watched=work, max_peak_bytes=64 * 2**20)
    assert result.cases == N_CASES and result.refused > 20 and result.accepted > 5
