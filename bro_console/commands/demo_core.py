"""``bro-console demo-core``: a worked SBHM + BRO example on a synthetic attachment map, printed."""

from __future__ import annotations

import argparse

from bro_console.cli import SEED, integer
from bro_console.core.acquisition import ACQUISITION_FUNCTIONS

HELP = "Print a worked example of the core: SBHM updates, posterior, incision candidates, next retraction."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--grid", type=integer(3), default=20, help="query grid is GRID x GRID at 5 mm (default 20)")
    parser.add_argument("--steps", type=integer(1), default=3, help="number of sequential updates (default 3)")
    parser.add_argument("--members", type=integer(1), default=20, help="ensemble members voting per point (default 20)")
    parser.add_argument("--acq", default="ei", choices=ACQUISITION_FUNCTIONS, help="acquisition function")
    parser.add_argument("--seed", type=SEED, default=0, help="random seed")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from bro_console.core.acquisition import select_acquisition_point_from_moments
    from bro_console.core.incision import incision_candidates
    from bro_console.core.metrics import auprc
    from bro_console.core.retraction import plan_retraction
    from bro_console.core.sbhm import SBHM

    rng = np.random.default_rng(args.seed)
    axis = (np.arange(args.grid) - (args.grid - 1) / 2) * 0.005
    queries = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    centre = rng.uniform(axis[0] / 2, axis[-1] / 2, 2)
    truth = (np.linalg.norm(queries - centre, axis=1) < 0.011).astype(int)
    print(f"{len(queries)} query points at 5 mm, one attachment disc of {truth.sum()} points at {np.round(centre, 3)} m")
    sbhm = SBHM(queries, gamma=1e4, prior_variance=1e4)
    for step in range(1, args.steps + 1):
        visible = rng.random(len(queries)) < 0.7
        votes = np.repeat(truth[visible], args.members)
        noisy = np.where(rng.random(votes.size) < 0.15, 1 - votes, votes)
        result = sbhm.update(np.repeat(queries[visible], args.members, axis=0), noisy, n_iter=20)
        moments = sbhm.predictive_moments(queries)
        mu = moments.mu
        candidates = incision_candidates(queries, mu, visible)
        q_star = select_acquisition_point_from_moments(args.acq, moments, rng)
        plan = plan_retraction(queries, mu, q_star, rng=rng)
        print(
            f"step {step}: {result.n_observations} labels at {result.n_unique_points} points, "
            f"AUPRC {auprc(truth, mu):.3f}, p(attached) at the disc centre "
            f"{mu[np.argmin(np.linalg.norm(queries - centre, axis=1))]:.3f}, max std {moments.std.max():.3f}, "
            f"{candidates.sum()} incision candidates, q* = {np.round(queries[q_star], 3)} m, "
            f"plane (a, b, c) = {tuple(round(v, 3) for v in plan.plane.as_tuple())} lifting "
            f"{plan.lifted_mask.sum()} points (cost {plan.cost:.2f})"
        )
    return 0
