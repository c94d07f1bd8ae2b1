"""``bro-console sessions list|show|export`` on a real store file."""

from __future__ import annotations

import json

from store_factory import make_info, make_record

from bro_console.cli import main
from bro_console.store import SessionStore


def make_store(path, n_sessions=2, n_steps=3):
    store = SessionStore(path)
    for _ in range(n_sessions):
        session_id = store.create_session(make_info())
        for index in range(n_steps):
            store.append_step(session_id, make_record(index))
    store.close()


def test_list_and_show(tmp_path, capsys):
    db = tmp_path / "s.db"
    make_store(db)
    assert main(["sessions", "list", str(db)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and "box" in lines[0] and "steps=3" in lines[1]
    assert main(["sessions", "list", str(db), "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [r["id"] for r in rows] == [1, 2] and rows[0]["n_steps"] == 3 and rows[0]["n_query_points"] == 25
    assert main(["sessions", "show", str(db), "last"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("session 2: scene box") and "retraction:override" in out
    assert len(out.strip().splitlines()) == 3 + 3
    assert main(["sessions", "show", str(db), "1", "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert [s["step"] for s in shown["steps"]] == [0, 1, 2]
    assert shown["steps"][2]["auprc"] == make_record(2).metrics.auprc
    assert shown["steps"][0]["seconds"] == make_record(0).total_seconds


def test_export_and_errors(tmp_path, capsys):
    db = tmp_path / "s.db"
    make_store(db, n_sessions=1, n_steps=2)
    assert main(["sessions", "export", str(db), "1", str(tmp_path / "out"), "--json"]) == 0
    paths = json.loads(capsys.readouterr().out)
    assert len(paths) == 2 + 2 * 2 and (tmp_path / "out" / "step_0001.npz").is_file()
    assert main(["sessions", "show", str(db), "9"]) == 2
    assert "no session 9" in capsys.readouterr().err
    assert main(["sessions", "list", str(tmp_path / "missing.db")]) == 2
    assert "no session store" in capsys.readouterr().err
    assert not (tmp_path / "missing.db").exists()
    assert main(["sessions", "show", str(db), "first"]) == 2
    assert "integer id or 'last'" in capsys.readouterr().err
