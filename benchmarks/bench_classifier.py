"""Ensemble inference time: 20 members, a 2,048-point cloud, a 40 x 40 query grid, on this CPU.

Compares, in one run and on the same input, the batched ensemble (all members in one pass of stacked
weights) with a Python loop over one-member ensembles, for the default architecture of the paper preset
(global feature over all 2,048 points) and of the dev preset (the shipped model's; 256 points).
Weights are random (timing does not depend on them). Target: batched <= 150 ms.

    python benchmarks/bench_classifier.py [--repeats 10] [--threads N]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

from bro_console.perception.ensemble import AttachmentEnsemble
from bro_console.perception.model import AttachmentNet
from bro_console.perception.training import PRESETS


def scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A 2,048-point tissue-like cloud (a slab, half of it lifted) over a 40 x 40 grid at 5 mm."""
    g = (np.arange(40) - 19.5) * 0.005
    x, y = np.meshgrid(g, g)
    queries = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    xy = rng.uniform(-0.08, 0.08, (2048, 2))
    z = np.where(xy[:, 0] < 0, 0.04 + 0.01 * rng.random(2048), 0.012 + 0.003 * rng.random(2048))
    return np.column_stack([xy, z]), queries


def best_ms(fn, repeats: int) -> tuple[float, float]:
    """Best wall-clock and best process-CPU milliseconds of ``fn`` (CPU time is the robust number when
    other jobs share the cores: wall time then includes waiting for a core)."""
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return 1000 * min(wall), 1000 * min(cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cloud, queries = scene(np.random.default_rng(0))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; cloud {cloud.shape}, queries {queries.shape}")
    for preset in ("paper", "dev"):
        config = PRESETS[preset].model
        ensemble = AttachmentEnsemble(AttachmentNet(config, list(range(20))))
        members = [ensemble.member(j) for j in range(20)]
        batched = best_ms(lambda: ensemble.predict_proba(cloud, queries), args.repeats)
        looped = best_ms(lambda: [m.predict_proba(cloud, queries) for m in members], max(1, args.repeats // 3))
        print(
            f"{preset:5s} (global points {config.global_points:4d}): batched {batched[0]:7.1f} ms wall "
            f"({batched[1]:7.1f} ms CPU)  per-member loop {looped[0]:7.1f} ms wall ({looped[1]:7.1f} ms CPU)  "
            f"loop / batched {looped[0] / batched[0]:4.1f}x  target <= 150 ms wall: "
            f"{'met' if batched[0] <= 150 else 'NOT met'}"
        )
    print(f"load average while running: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
