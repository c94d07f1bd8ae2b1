"""``bro-console run``: a headless dissection on the simulator (autonomous), recorded in a session file."""

from __future__ import annotations

import argparse
import json
import sys

from bro_console.core.acquisition import ACQUISITION_FUNCTIONS
from bro_console.core.retraction import PLANE_FAMILIES

HELP = "Run a headless simulated dissection (Algorithm 1), printing per-step metrics; resumable."


def add_loop_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``run`` and ``serve``: the loop's settings."""
    parser.add_argument("--scene", default="box", help="box, cylinder, ellipsoid or a scene TOML path (default box)")
    parser.add_argument("--seed", type=int, default=7, help="scene and run seed (default 7)")
    parser.add_argument("--acq", default="ei", choices=ACQUISITION_FUNCTIONS, help="acquisition function")
    parser.add_argument("--eps", type=float, default=None, help="acquisition eps (default: paper's per function)")
    parser.add_argument("--gamma", type=float, default=1e4, help="SBHM RBF gamma, m^-2 (default 1e4)")
    parser.add_argument("--prior-variance", type=float, default=1e4, help="SBHM prior variance (default 1e4)")
    parser.add_argument("--em-iterations", type=int, default=20, help="EM iterations per update (default 20)")
    parser.add_argument("--em-tol", type=float, default=None, help="EM stopping tolerance on xi (default none)")
    parser.add_argument("--incision-preset", default="simulation", choices=["simulation", "real-world"])
    parser.add_argument("--classifier", default="ensemble", choices=["ensemble", "single-noisy"],
                        help="the shipped ensemble, or member 0 with logit noise (noise study)")
    parser.add_argument("--noise-std", type=float, default=2.0, help="logit noise std for single-noisy (default 2)")
    parser.add_argument("--weights", default=None, help="ensemble weights file (default: the shipped ensemble)")
    parser.add_argument("--steps", type=int, default=20, help="step limit (default 20)")
    parser.add_argument("--plane-family", default="centre", choices=PLANE_FAMILIES,
                        help="retraction planes: the paper's half-planes through the tissue centre (default), "
                             "or free offsets (an extension)")
    parser.add_argument("--psm-urdf", default=None,
                        help="arm model for rendering and occlusion (default: the generated scenes/psm/psm.urdf)")


def settings_from_args(args: argparse.Namespace, mode: str):
    """LoopSettings from the shared options."""
    from bro_console.loop.settings import LoopSettings

    return LoopSettings(
        acquisition=args.acq, eps=args.eps, gamma=args.gamma, prior_variance=args.prior_variance,
        em_iterations=args.em_iterations, em_tol=args.em_tol, incision_preset=args.incision_preset,
        classifier=args.classifier, logit_noise_std=args.noise_std, max_steps=args.steps, mode=mode,
        plane_family=args.plane_family, seed=args.seed,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_loop_arguments(parser)
    parser.add_argument("--mode", default="autonomous", choices=["autonomous"],
                        help="headless runs are autonomous; use 'serve' to supervise")
    parser.add_argument("--session", default=None, help="SQLite session file to record into (created if missing)")
    parser.add_argument("--resume", type=int, default=None, metavar="SESSION",
                        help="continue session SESSION of --session from its last committed step")
    parser.add_argument("--json", action="store_true", help="one JSON object per step and a final summary")


def _step_line(record) -> str:
    m = record.metrics
    accuracy = "-" if m.incision_accuracy is None else f"{m.incision_accuracy:.2f}"
    times = ", ".join(f"{k} {v:.2f}" for k, v in record.timings_s.items() if v >= 0.005)
    auprc = "-" if m.auprc is None else f"{m.auprc:.3f}"
    return (f"step {record.index:2d}: discs left {m.discs_left}, AUPRC {auprc}, incision accuracy {accuracy} "
            f"({len(record.proposal.incision_indices)} candidates), {record.total_seconds:.1f} s ({times})")


def _step_json(record, query_points) -> dict:
    m = record.metrics
    q_star = record.executed.q_star_index
    return {
        "step": record.index, "discs_left": m.discs_left, "auprc": m.auprc, "incision_accuracy": m.incision_accuracy,
        "q_star": [float(v) for v in query_points[q_star][:2]], "q_star_index": int(q_star),
        "incision_candidates": int(len(record.proposal.incision_indices)), "seconds": record.total_seconds,
        "timings_s": record.timings_s,
    }


def run(args: argparse.Namespace) -> int:
    import logging

    from bro_console.loop.simulation import resume_simulated_loop, simulated_loop

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    store = None
    if args.session is not None:
        from pathlib import Path

        from bro_console.store import SessionStore

        Path(args.session).parent.mkdir(parents=True, exist_ok=True)
        store = SessionStore(args.session)
    elif args.resume is not None:
        print("run: --resume needs --session FILE", file=sys.stderr)
        return 2
    try:
        if args.resume is not None:
            loop = resume_simulated_loop(store, args.resume)
        else:
            loop = simulated_loop(args.scene, args.seed, settings_from_args(args, "autonomous"), store=store,
                                  psm_urdf=args.psm_urdf)
    except (ValueError, FileNotFoundError, LookupError) as error:
        print(f"run: {error}", file=sys.stderr)
        return 2
    if not args.json:
        where = f", session {loop.session_id} in {args.session}" if store is not None else ""
        print(f"dissection of {args.scene} (seed {args.seed}), {loop.query_points.shape[0]} query points, "
              f"acquisition {loop.acquisition}{where}; starting at step {loop.step_index}")
    records = []
    while not loop.finished and loop.step_index < loop.settings.max_steps:
        outcome = loop.step()
        if outcome.record is None:
            print(f"run: step {loop.step_index} not completed: {outcome.reason}", file=sys.stderr)
            break
        records.append(outcome.record)
        print(json.dumps(_step_json(outcome.record, loop.query_points)) if args.json else _step_line(outcome.record),
              flush=True)
    last = loop.last_record
    discs_left = None if last is None else last.metrics.discs_left
    summary = {
        "summary": True, "session": loop.session_id, "steps": loop.step_index, "discs_left": discs_left,
        "complete": discs_left == 0, "seconds": sum(r.total_seconds for r in records),
        "reason": "all discs removed" if discs_left == 0 else ("step limit" if loop.step_index >= loop.settings.max_steps else "interrupted"),
    }
    print(json.dumps(summary) if args.json else
          f"done: {summary['steps']} steps, discs left {discs_left} ({summary['reason']}), {summary['seconds']:.1f} s")
    loop.events.close()
    return 0 if discs_left == 0 or loop.step_index >= loop.settings.max_steps else 1
