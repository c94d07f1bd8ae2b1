"""Session-store cost of one loop step at the paper's scale: 30 x 30 query grid (5 mm), d = 901.

Builds one realistic step (a real SBHM after two 20-iteration updates, Sigma_f from 500 Monte-Carlo draws,
a 20-member ensemble's probabilities, a 20,000-point cloud), then times, side by side in one run:
encoding (npz, compressed vs not), the SQLite write (one transaction per step, WAL, synchronous=FULL) and
reading a step back, and prints the bytes each step takes in the file.

    python benchmarks/bench_store.py [--steps 5]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bro_console.core.sbhm import SBHM
from bro_console.records import (
    LabelCounts,
    OperatorDecision,
    Proposal,
    SessionInfo,
    StepMetrics,
    StepRecord,
    rng_state,
)
from bro_console.store import SessionStore
from bro_console.store.codec import pack_arrays, state_arrays, step_arrays


def paper_scale_step(rng: np.random.Generator) -> tuple[SessionInfo, StepRecord]:
    axis = np.arange(30) * 0.005
    query = np.stack(np.meshgrid(axis, axis, indexing="ij"), axis=-1).reshape(-1, 2)
    n_members, n_query = 20, len(query)
    attached = np.linalg.norm(query - [0.05, 0.1], axis=1) < 0.012
    sbhm = SBHM(query, gamma=1e4, prior_variance=1e4)
    for _ in range(2):
        visible = rng.uniform(size=n_query) < 0.7
        labels = (attached[None, :] ^ (rng.uniform(size=(n_members, n_query)) < 0.2))[:, visible]
        sbhm.update(np.tile(query[visible], (n_members, 1)), labels.reshape(-1).astype(np.int64))
    mu_f, sigma_f = sbhm.predict(query, n_samples=500, rng=rng)
    logits = rng.normal(size=(n_members, n_query, 3)).astype(np.float32)
    probabilities = np.exp(logits) / np.exp(logits).sum(axis=2, keepdims=True)
    info = SessionInfo(scene="box", settings={"acq": "ei"}, seed=7, robot_backend="sim", query_points=query)
    record = StepRecord(
        index=0, cloud=rng.uniform(-0.1, 0.1, size=(20_000, 3)),
        cloud_colors=rng.integers(0, 256, size=(20_000, 3), dtype=np.uint8), probabilities=probabilities,
        observations=LabelCounts.from_labels(np.tile(query[visible], (n_members, 1)), labels.reshape(-1)),
        sbhm_state=sbhm.to_dict(), mu_f=np.clip(mu_f, 0.0, 1.0), sigma_f=sigma_f,
        proposal=Proposal(int(np.argmax(mu_f)), np.array([0.6, 0.8, 0.07]), np.flatnonzero(mu_f > 0.9)),
        rng_state=rng_state(rng), decisions=(OperatorDecision("retraction", "approve", "autonomous"),),
        timings_s={"update": 1.0}, metrics=StepMetrics(auprc=0.7, discs_left=2),
    )
    return info, record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="steps written and read per variant")
    args = parser.parse_args()
    info, record = paper_scale_step(np.random.default_rng(0))
    raw_mb = sum(a.nbytes for a in step_arrays(record).values()) / 1e6
    raw_mb += sum(np.asarray(v).nbytes for v in record.sbhm_state.values()) / 1e6
    print(f"one step: N = {record.mu_f.size} query points, d = {record.sbhm_state['mean'].size}, "
          f"cloud {len(record.cloud)} points; raw arrays {raw_mb:.2f} MB")
    results = {}
    for compress in (True, False):
        name = "compressed" if compress else "uncompressed"
        encode = []
        for _ in range(args.steps):
            start = time.perf_counter()
            pack_arrays(step_arrays(record), compress=compress)
            pack_arrays(state_arrays(record.sbhm_state), compress=compress)
            encode.append(time.perf_counter() - start)
        with tempfile.TemporaryDirectory() as tmp:
            store = SessionStore(Path(tmp) / "bench.db", compress=compress)
            session_id = store.create_session(info)
            write, read = [], []
            for index in range(args.steps):
                step = StepRecord(**{**record.__dict__, "index": index})
                start = time.perf_counter()
                store.append_step(session_id, step)
                write.append(time.perf_counter() - start)
            for index in range(args.steps):
                start = time.perf_counter()
                store.step(session_id, index)
                read.append(time.perf_counter() - start)
            per_step = store.step_summaries(session_id)[0].stored_bytes
            store.close()
            file_mb = sum(p.stat().st_size for p in Path(tmp).iterdir()) / 1e6
        results[name] = (per_step, np.median(encode), np.median(write), np.median(read), file_mb)
        print(f"{name:>12}: {per_step / 1e6:6.2f} MB per step stored; encode {1e3 * np.median(encode):6.0f} ms, "
              f"append_step (encode + SQLite commit) {1e3 * np.median(write):6.0f} ms, step() read "
              f"{1e3 * np.median(read):6.0f} ms (medians of {args.steps}); file + WAL {file_mb:.1f} MB")
    c, u = results["compressed"], results["uncompressed"]
    print(f"compressed / uncompressed: size {c[0] / u[0]:.2f}, write time {c[2] / u[2]:.2f}, "
          f"read time {c[3] / u[3]:.2f}")


if __name__ == "__main__":
    main()
