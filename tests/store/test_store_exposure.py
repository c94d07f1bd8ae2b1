"""Issue 21: a step's exposure judgement and the loop's exposure memory survive the store, and
``sessions show`` prints the judgement."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from store_factory import make_info, make_record

from bro_console.cli import main
from bro_console.store import SessionStore


def test_q_star_exposed_and_the_exposure_memory_round_trip_and_show(tmp_path, capsys):
    path = tmp_path / "s.db"
    failures = np.array([[3, 0, 0], [7, 1, 1]], np.int64)
    records = [replace(make_record(0), q_star_exposed=True, exposure_failures=failures[:0]),
               replace(make_record(1), q_star_exposed=False, exposure_failures=failures),
               make_record(2)]  # a step with no judgement (as before issue 21)
    with SessionStore(path) as store:
        sid = store.create_session(make_info())
        for record in records:
            store.append_step(sid, record)
        back = list(store.steps(sid))
        details = [s.details["executed_retraction"]["q_star_exposed"] for s in store.step_summaries(sid)]
    assert [r.q_star_exposed for r in back] == [True, False, None] == details
    np.testing.assert_array_equal(back[1].exposure_failures, failures)
    assert back[0].exposure_failures.shape == (0, 3) and back[2].exposure_failures is None
    assert main(["sessions", "show", str(path), str(sid)]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.split()[:2] == ["step", "q*"])
    assert "exposed" in lines[header]
    assert [line.split()[2] for line in lines[header + 1:header + 4]] == ["yes", "NO", "-"]
