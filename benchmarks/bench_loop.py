"""Time of each stage of one loop step on the box scene (5 mm grid), at the paper's settings and faster ones.

Run: ``python benchmarks/bench_loop.py [--steps 3] [--seed 7]``.

For each configuration the same dissection (scene seed, loop seed) runs ``--steps`` steps with the shipped
ensemble; printed: the mean seconds per stage (trajectory planning and the rest observation, retraction
physics, observation, classification, SBHM update, prediction, incision, release, planning of the next
proposal, store write) and "computation" = everything but the physics and the robot's motion. Compared:
1. the paper's method: 20 EM iterations from xi = 0;
2. EM to a tolerance (1e-4 on xi), cold start;
3. EM to the same tolerance, xi warm-started from the previous step.
2 and 3 give a different posterior from 1 (SPEC section 2); printed: the largest difference in mu_f
from 1 at step 0 (same data everywhere), and between 2 and 3 at every step.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bro_console.loop.settings import LoopSettings
from bro_console.loop.composition import load_classifier
from bro_console.loop.events import StepCommitted
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

PHYSICS = ("retract", "release")


def run(config: dict, steps: int, seed: int, classifier, store_dir: Path) -> tuple[dict[str, float], list]:
    settings = LoopSettings(max_steps=steps, seed=seed, **config)
    store = SessionStore(store_dir / f"{time.monotonic_ns()}.db")
    loop = simulated_loop("box", seed, settings, store=store, classifier=classifier)
    stage_seconds: dict[str, list[float]] = {}
    store_seconds: list[float] = []
    loop.subscribe(lambda e: store_seconds.append(e.store_seconds) if isinstance(e, StepCommitted) else None)
    records = loop.run()
    loop.events.close()
    for record in records:
        for stage, seconds in record.timings_s.items():
            stage_seconds.setdefault(stage, []).append(seconds)
    means = {stage: float(np.mean(v)) for stage, v in stage_seconds.items()}
    means["store"] = float(np.mean(store_seconds)) if store_seconds else 0.0
    return means, records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    classifier = load_classifier(LoopSettings())
    configs = {
        "paper (20 EM iterations)": {},
        "tolerance 1e-4": {"em_iterations": 500, "em_tol": 1e-4},
        "tolerance 1e-4 + warm start": {"em_iterations": 500, "em_tol": 1e-4, "em_warm_start": True},
    }
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, config in configs.items():
            results[name] = run(config, args.steps, args.seed, classifier, Path(tmp))
    stages = sorted({s for means, _ in results.values() for s in means})
    print(f"box scene, seed {args.seed}, {args.steps} steps each; mean seconds per step")
    print(f"{'stage':<14}" + "".join(f"{name:>30}" for name in results))
    for stage in stages:
        print(f"{stage:<14}" + "".join(f"{means.get(stage, 0.0):>30.3f}" for means, _ in results.values()))
    computation = {name: sum(v for s, v in means.items() if s not in PHYSICS) for name, (means, _) in results.items()}
    print(f"{'computation':<14}" + "".join(f"{computation[name]:>30.3f}" for name in results))
    iterations = {name: [int(r.em_iterations) for r in recs] for name, (_, recs) in results.items()}
    print("EM iterations per step: " + "; ".join(f"{k}: {v}" for k, v in iterations.items()))
    # Step 0 sees the same data in every configuration (later steps follow different q*).
    base = results["paper (20 EM iterations)"][1][0].mu_f
    for name, (_, recs) in results.items():
        print(f"step 0, max |mu_f - paper's|, {name}: {float(np.abs(recs[0].mu_f - base).max()):.2e}")
    cold, warm = results["tolerance 1e-4"][1], results["tolerance 1e-4 + warm start"][1]
    same = [float(np.abs(a.mu_f - b.mu_f).max()) for a, b in zip(cold, warm)]
    print(f"max |mu_f cold - warm| per step at tolerance 1e-4: {', '.join(f'{d:.1e}' for d in same)}")


if __name__ == "__main__":
    main()
