"""A writer killed inside a step transaction leaves no partial row; readers run alongside a writer (WAL)."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

from store_factory import make_info, make_record
from waits import wait_until

from bro_console.store import SessionStore, StepNotFoundError

WRITER = textwrap.dedent(
    """
    import pathlib, signal, sys
    sys.path.insert(0, {factory_dir!r})
    from store_factory import make_info, make_record
    from bro_console.store import SessionStore

    path, marker, n_steps, hang_at = sys.argv[1], pathlib.Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    state = {{"index": 0}}

    def before_commit():
        if state["index"] == hang_at:
            marker.write_text("inside the transaction of step %d" % hang_at)
            signal.pause()  # hang inside the transaction until killed

    store = SessionStore(path, before_commit=before_commit)
    session_id = store.create_session(make_info())
    marker.write_text("session created")
    for index in range(n_steps):
        state["index"] = index
        store.append_step(session_id, make_record(index))
    marker.write_text("done")
    """
)


def start_writer(tmp_path: Path, n_steps: int, hang_at: int) -> tuple[subprocess.Popen, Path, Path]:
    script = tmp_path / "writer.py"
    script.write_text(WRITER.format(factory_dir=str(Path(__file__).parent)))
    db, marker = tmp_path / "s.db", tmp_path / "marker"
    process = subprocess.Popen([sys.executable, str(script), str(db), str(marker), str(n_steps), str(hang_at)],
                               env={**os.environ, "OMP_NUM_THREADS": "1"})
    return process, db, marker


def wait_for(marker: Path, process: subprocess.Popen, *texts: str, timeout_s: float = 60.0) -> str:
    """Wait until the writer's marker holds one of ``texts``; its whole content."""
    def reached() -> str:
        content = marker.read_text() if marker.exists() else ""
        if any(text in content for text in texts):
            return content
        assert process.poll() is None, f"writer exited with {process.returncode} before {texts}"
        return ""

    return wait_until(reached, timeout_s, f"the writer's marker {texts}", poll_s=0.05)


def test_kill_inside_the_step_transaction_leaves_no_partial_row(tmp_path):
    process, db, marker = start_writer(tmp_path, n_steps=3, hang_at=2)
    try:
        assert "step 2" in wait_for(marker, process, "inside the transaction")
        # while the writer holds the write transaction, a reader sees the two committed steps only
        reader = SessionStore(db, create=False)
        assert reader.session(1).n_steps == 2 and reader.last_step(1).index == 1
        reader.close()
        os.kill(process.pid, signal.SIGKILL)
        assert process.wait(timeout=30) == -signal.SIGKILL
    finally:
        if process.poll() is None:
            process.kill()
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert conn.execute("SELECT step_index FROM steps ORDER BY step_index").fetchall() == [(0,), (1,)]
    store = SessionStore(db, create=False)
    assert store.session(1).n_steps == 2
    try:
        store.step(1, 2)
        raise AssertionError("the killed step must not be readable")
    except StepNotFoundError:
        pass
    # the run can go on from the last committed step
    store.append_step(1, make_record(2))
    assert store.step(1, 2).index == 2 and store.session(1).n_steps == 3


def test_reader_sees_whole_steps_while_another_process_writes(tmp_path):
    n_steps = 8
    process, db, marker = start_writer(tmp_path, n_steps=n_steps, hang_at=-1)
    seen: set[int] = set()
    try:
        # Opened once the writer has its session (opening while it creates the file can meet its schema lock).
        wait_for(marker, process, "session created", "done")
        reader = SessionStore(db, create=False)
        while True:
            exited = process.poll() is not None
            finished = marker.read_text() == "done"  # (written before the writer exits)
            assert finished or not exited, f"writer exited early with {process.returncode}"
            stored = reader.session(1)
            summaries = reader.step_summaries(1)
            # two reads, two snapshots: the second may see more steps, never a gap or a partial step
            assert [s.index for s in summaries] == list(range(len(summaries))) and len(summaries) >= stored.n_steps
            if stored.n_steps:
                last = reader.last_step(1)
                assert last.sigma_f.shape == (25, 25)
                seen.add(last.index)
            if finished:
                break
        assert process.wait(timeout=30) == 0
    finally:
        if process.poll() is None:
            process.kill()
    assert reader.session(1).n_steps == n_steps and (n_steps - 1) in seen
    assert make_info().scene == reader.session(1).info.scene
