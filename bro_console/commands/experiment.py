"""``bro-console experiment``: the paper's simulation study (issue 7), paired and resumable, on a local
process pool or a Ray cluster; writes steps.csv, figures and report.md (see :mod:`bro_console.experiments`)."""

from __future__ import annotations

import argparse
import shlex
import sys

from bro_console.cli import SEED, integer, real, refuse
from bro_console.core.exposure import EXPOSURE_POLICIES
from bro_console.core.retraction import PLANE_FAMILIES

HELP = "run the simulated-dissection study (acquisitions vs random, noise study); CSV, figures, report"


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=("quick", "paper", "ours"), default=None,
                        help="quick: < 15 min on 2 cores (6 trials, 12 steps); paper: 30 trials, 20 steps, the "
                             "paper's loop; ours: the paper's study with this product's loop (exposure feedback) "
                             "on the step-0 screen. Flags below override the preset")
    parser.add_argument("--scenes", type=_names, default=None, help="comma list of box,cylinder,ellipsoid or .toml paths")
    parser.add_argument("--trials", type=integer(1), default=None, help="trials per scene (paper 30)")
    parser.add_argument("--steps", type=integer(1), default=None, help="step limit per dissection (paper 20)")
    parser.add_argument("--acq", type=_names, default=None, help="comma list of ei,nei,ucb,random,bald")
    parser.add_argument("--seed", type=SEED, default=None, help="master seed (trial seeds derive from it)")
    parser.add_argument("--noise-study", action=argparse.BooleanOptionalAction, default=None,
                        help="also run the single-noisy-classifier study (on in the presets)")
    parser.add_argument("--mc-samples", type=integer(2), default=None, help="Monte-Carlo draws for Sigma_f")
    parser.add_argument("--em-iterations", type=integer(1), default=None, help="SBHM EM iterations per update (paper 20)")
    parser.add_argument("--plane-samples", type=integer(1), default=None, help="candidate retraction planes per step")
    parser.add_argument("--plane-family", choices=PLANE_FAMILIES, default=None,
                        help="retraction planes: centre (the paper's, through the tissue centre; default) or "
                             "free (offset optimised too)")
    parser.add_argument("--exposure-policy", choices=EXPOSURE_POLICIES, default=None,
                        help="what the loop does when a retraction did not expose its q*: none (the paper's loop), "
                             "tabu or margin (see bro_console.core.exposure)")
    parser.add_argument("--em", choices=("paper", "converged"), default=None,
                        help="the SBHM's EM settings (bro_console.core.sbhm.EM_PRESETS): paper (20 iterations, "
                             "prior 1e4; the paper preset) or converged (prior 1, to convergence; the ours preset)")
    parser.add_argument("--screen", action=argparse.BooleanOptionalAction, default=None,
                        help="compare on the step-0 screen: the first --trials candidates whose step 0 leaves a "
                             "disc attached (on in the ours preset)")
    parser.add_argument("--screen-folder", default=None,
                        help="where the step-0 screen is kept (default --out); studies with the same step-0 "
                             "settings can share one")
    parser.add_argument("--max-candidates", type=integer(1), default=None,
                        help="screen at most this many candidate trials per scene (default 400)")
    parser.add_argument("--out", default="results", help="results folder; an interrupted run there is resumed")
    parser.add_argument("--ray-address", default=None,
                        help="run trials as Ray tasks on this cluster (auto | HOST:PORT); default: local process pool")
    parser.add_argument("--workers", type=integer(1), default=None, help="process-pool size (default: one per core)")
    parser.add_argument("--weights", default=None, help="ensemble weights (default: scenes/models/attachment_ensemble.pt)")
    parser.add_argument("--untrained-members", type=integer(1), default=None,
                        help="development only: an untrained seeded ensemble of this many members instead of weights")
    parser.add_argument("--time-budget-s", type=real(0.0), default=None,
                        help="stop after this many seconds and report on the finished units (resume later); "
                             "0 = only re-merge and report")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--compare", nargs=2, metavar=("A", "B"), default=None,
                        help="run nothing: print the paired comparison A - B of two finished results folders "
                             "of the same trials (same --seed and --steps), as markdown")


def run(args: argparse.Namespace) -> int:
    from bro_console.commands.run import classifier_of
    from bro_console.experiments.compare import comparison_report
    from bro_console.experiments.config import PAPER_METHODS, ClassifierSource, ExperimentConfig, preset
    from bro_console.experiments.runner import run_experiment

    if args.compare is not None:
        refuse(args, [dest for dest in args._options if dest not in ("help", "compare")],
               "with --compare (it only compares two finished results folders)")
        try:
            print(comparison_report(*args.compare), end="")
        except (ValueError, FileNotFoundError) as error:
            print(f"bro-console experiment: {error}", file=sys.stderr)
            return 2
        return 0

    overrides = {
        "scenes": args.scenes, "trials": args.trials, "steps": args.steps, "methods": args.acq, "seed": args.seed,
        "noise_study": args.noise_study, "mc_samples": args.mc_samples, "em_iterations": args.em_iterations,
        "plane_samples": args.plane_samples, "plane_family": args.plane_family,
        "exposure_policy": args.exposure_policy, "screen": args.screen,
    }
    if args.ray_address is not None:
        refuse(args, ("workers",), "with --ray-address (the cluster schedules the trials)")
    if args.untrained_members is not None:
        refuse(args, ("weights",), "with --untrained-members (the untrained ensemble replaces the weights)")
    elif args.weights is not None:
        classifier_of(args)  # a missing or incompatible file fails here, naming --weights, not in every worker
    try:
        if args.preset is None:
            defaults = {"methods": (*PAPER_METHODS, "bald"), "noise_study": False}
            config = ExperimentConfig(**{**defaults, **{k: v for k, v in overrides.items() if v is not None}})
        else:
            config = preset(args.preset, **overrides)
        if args.em is not None:
            from bro_console.core.sbhm import EM_PRESETS

            config = config.with_em(EM_PRESETS[args.em])
        source = ClassifierSource(args.weights, args.untrained_members)
        outputs = run_experiment(
            config, args.out, source,
            backend="process" if args.ray_address is None else "ray",
            workers=args.workers, ray_address=args.ray_address, progress=not args.no_progress,
            command=shlex.join(["bro-console", *sys.argv[1:]]), time_budget_s=args.time_budget_s,
            screen_folder=args.screen_folder,
            **({} if args.max_candidates is None else {"max_candidates": args.max_candidates}),
        )
    except (ValueError, FileNotFoundError) as error:
        print(f"bro-console experiment: {error}", file=sys.stderr)
        return 2
    print(f"{outputs.units_run} dissections run, {outputs.units_resumed} resumed, {len(outputs.failures)} failed "
          f"in {outputs.wall_s:.0f} s -> {outputs.report}")
    return 0 if not outputs.failures else 1
