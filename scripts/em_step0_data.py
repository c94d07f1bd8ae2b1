"""Step-0 labelled data sets from the simulator and the shipped ensemble, for the EM-settings study (issue 21).

One headless step of the loop (random first retraction, observe, classify) per (primitive, trial); the data
set D_0 the SBHM is fed, the truth y_0 and the query grid are saved to one ``.npz`` per trial. Trial seeds come
from :meth:`ExperimentConfig.trial_seed` of a master seed the study presets never use (101 choose, 202 test).

Run: ``python scripts/em_step0_data.py --out /work/results/em_step0 --trials 16``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bro_console.experiments.config import PAPER_SCENES, ExperimentConfig
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.perception.ensemble import AttachmentEnsemble

SPLITS = {"choose": 101, "test": 202}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--trials", type=int, default=16)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    ensemble = AttachmentEnsemble.load(None)
    jobs = [(split, scene, trial) for trial in range(args.trials) for split in SPLITS for scene in PAPER_SCENES]
    for split, scene, trial in tqdm(jobs, desc="step-0 data"):
        path = args.out / f"{split}-{scene}-{trial:03d}.npz"
        if path.exists():
            continue
        seed = ExperimentConfig(seed=SPLITS[split]).trial_seed(scene, trial)
        loop = simulated_loop(scene, seed, LoopSettings(acquisition="random", max_steps=1, seed=seed),
                              classifier=ensemble)
        record = loop.step().record
        if record is None:
            continue
        d = record.observations
        np.savez(path, query_points=loop.query_points, points=d.points, ones=d.ones, total=d.total,
                 truth=np.asarray(record.truth), visible=np.asarray(record.visible), seed=seed)


if __name__ == "__main__":
    main()
