"""``bro-console datagen``: simulate classifier training examples into a folder (see
:mod:`bro_console.perception.datagen` for the file format)."""

from __future__ import annotations

import argparse

from bro_console.cli import SEED, integer, refuse
from bro_console.commands.run import scene_config

HELP = "Simulate attachment-classifier training examples (random tissue, discs, retraction, cloud, labels)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", required=True, help="box | cylinder | ellipsoid, or a scene TOML path")
    parser.add_argument("--n", type=integer(1), required=True,
                        help="number of tissues (indices 0..n-1); each gives --retractions examples")
    parser.add_argument("--seed", type=SEED, default=0, help="base seed; tissue i uses a hash of (seed, i)")
    parser.add_argument("--plane-family", choices=("centre", "free", "mix"), default="centre",
                        help="retraction planes: the paper's half-planes through the tissue centre (default, what "
                             "the loop uses), free offsets, or a 50/50 mix")
    parser.add_argument("--retractions", type=integer(1), default=1,
                        help="retractions per sampled tissue, each from rest (reuses the mesh; default 1)")
    parser.add_argument("--out", required=True, help="output folder, e.g. data/box")
    parser.add_argument("--workers", type=integer(1), default=None,
                        help="local processes (default: all cores; not with --ray-address)")
    parser.add_argument("--ray-address", default=None,
                        help="run on a Ray cluster instead ('auto', 'ray://host:10001', or 'local')")
    parser.add_argument("--points", type=integer(1), default=2048, help="points per cloud (default 2048)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from bro_console.perception.datagen import generate

    if args.ray_address is not None:
        refuse(args, ("workers",), "with --ray-address (the cluster schedules the work)")
    scene_config(args)
    result = generate(
        args.scene, args.n, args.seed, args.out,
        workers=args.workers, ray_address=args.ray_address, n_points=args.points,
        plane_family=args.plane_family, retractions=args.retractions, progress=not args.no_progress,
    )
    print(
        f"{result.examples} examples in {result.out_dir} ({result.written} tissues simulated now, "
        f"{result.skipped} already there, {len(result.failed)} retractions failed: {result.failed[:10]}; "
        f"{result.examples_per_hour:.0f} examples per hour)"
    )
    return 0
