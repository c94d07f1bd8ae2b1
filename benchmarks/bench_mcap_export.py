"""MCAP export of a paper-scale session: 20 steps on a 30 x 30 query grid (issue 17 asks for under 10 s).

Writes a session of ``--steps`` realistic steps (bench_store's paper-scale step: a real SBHM, Sigma_f from
500 Monte-Carlo draws, a 20-member ensemble's probabilities, a 20,000-point coloured cloud; here with the
acquisition layer, the executed retraction, the points cut and the arm's joints too), then times
``bro-console sessions export FILE SESSION OUT --format mcap`` in this process (reading the steps back from
SQLite, encoding every channel, zstd-compressed chunks) and, apart, the store read alone, so the MCAP
part can be told from it. Prints the medians, the file size and the ratio to the 10 s budget.

    python benchmarks/bench_mcap_export.py [--steps 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from bench_store import paper_scale_step

from bro_console.cli import main as cli
from bro_console.records import ExecutedRetraction, RetractionChoice
from bro_console.store import SessionStore

BUDGET_S = 10.0


def write_session(path: Path, steps: int) -> None:
    """A session file of ``steps`` paper-scale steps."""
    rng = np.random.default_rng(0)
    info, record = paper_scale_step(rng)
    n_query = record.mu_f.size
    cut = np.zeros(n_query, bool)
    cut[record.proposal.incision_indices[:5]] = True
    record = replace(
        record, acquisition="ei", acquisition_values=rng.uniform(size=n_query),
        planned=RetractionChoice(3, np.array([0.6, 0.8, 0.07])),
        executed=ExecutedRetraction(3, np.array([0.6, 0.8, 0.07]), True),
        executed_incision=np.flatnonzero(cut), cut=cut, visible=rng.uniform(size=n_query) < 0.7,
        driver_state={"driver": "SimDriver", "joints": [0.1, -0.2, 0.12, 0.0, 0.3, -0.1], "jaw_rad": 0.5})
    store = SessionStore(path)
    session_id = store.create_session(info)
    start = time.time() - steps
    for index in range(steps):
        store.append_step(session_id, replace(record, index=index, created_s=start + index))
    store.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20, help="steps in the session (default 20)")
    parser.add_argument("--repeats", type=int, default=3, help="timed exports (default 3)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        session = Path(tmp) / "session.db"
        write_session(session, args.steps)
        reads, exports = [], []
        for repeat in range(args.repeats):
            start = time.perf_counter()
            store = SessionStore(session, create=False)
            n_read = sum(1 for _ in store.steps(1))
            store.close()
            reads.append(time.perf_counter() - start)
            out = Path(tmp) / f"session-{repeat}.mcap"
            start = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):
                code = cli(["sessions", "export", str(session), "1", str(out), "--format", "mcap"])
            exports.append(time.perf_counter() - start)
            assert code == 0 and n_read == args.steps
        size_mb = out.stat().st_size / 1e6
        db_mb = session.stat().st_size / 1e6
    export_s, read_s = float(np.median(exports)), float(np.median(reads))
    print(f"session: {args.steps} steps, 30 x 30 query grid (N = 900), 20,000-point clouds; session file {db_mb:.1f} MB")
    print(f"sessions export --format mcap: {export_s:.2f} s (median of {args.repeats}; "
          f"{', '.join(f'{t:.2f}' for t in exports)} s); reading the steps from SQLite alone {read_s:.2f} s; "
          f"{1e3 * export_s / args.steps:.0f} ms per step; MCAP file {size_mb:.1f} MB")
    print(f"export / {BUDGET_S:.0f} s budget: {export_s / BUDGET_S:.2f} ({'within' if export_s < BUDGET_S else 'OVER'} budget)")


if __name__ == "__main__":
    main()
