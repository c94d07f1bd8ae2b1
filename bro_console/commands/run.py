"""``bro-console run``: a headless dissection (autonomous), recorded in a session file: on the simulator, or
offline on a recording (``--recorded``: a depth-frame folder or a bag; see :mod:`bro_console.loop.recorded`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bro_console.cli import SEED, CommandError, UsageError, integer, option_error, real, refuse
from bro_console.commands._recording import (BAG_TOPIC_OPTIONS, add_topic_arguments, is_bag_recording,
                                             open_recording, recording_source)
from bro_console.core.acquisition import ACQUISITION_FUNCTIONS, ACQUISITIONS
from bro_console.core.retraction import PLANE_FAMILIES
from bro_console.core.sbhm import SOLVERS

if TYPE_CHECKING:
    from bro_console.loop.settings import LoopSettings
    from bro_console.sim.config import SceneConfig

HELP = ("Run a headless dissection (Algorithm 1) on the simulator, or offline on a recording (--recorded), "
        "printing per-step metrics; resumable.")


def add_loop_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``run`` and ``serve``: the loop's settings."""
    parser.add_argument("--scene", default="box", help="box, cylinder, ellipsoid or a scene TOML path (default box)")
    parser.add_argument("--seed", type=SEED, default=7, help="scene and run seed (default 7)")
    parser.add_argument("--acq", default="ei", choices=ACQUISITION_FUNCTIONS, help="acquisition function")
    parser.add_argument("--eps", type=real(0.0), default=None, help="acquisition eps (default: paper's per function)")
    parser.add_argument("--gamma", type=real(above=0.0), default=1e4, help="SBHM RBF gamma, m^-2 (default 1e4)")
    parser.add_argument("--prior-variance", type=real(above=0.0), default=1e4, help="SBHM prior variance (default 1e4)")
    parser.add_argument("--em-iterations", type=integer(1), default=20, help="EM iterations per update (default 20)")
    parser.add_argument("--em-tol", type=real(above=0.0), default=None, help="EM stopping tolerance on xi (default none)")
    parser.add_argument("--em-accelerate", action="store_true",
                        help="SQUAREM-accelerated EM (same fixed point in fewer iterations; use with --em-tol)")
    parser.add_argument("--sbhm-solver", default="auto", choices=SOLVERS,
                        help="SBHM update solver: auto (by size; default), the exact data or weight form, local "
                             "(exact means, windowed variances) or spectral (the hinge lattice's eigenbasis, for "
                             "grids finer than the RBF such as 2.5 mm; issue 25)")
    parser.add_argument("--incision-preset", default="simulation", choices=["simulation", "real-world"])
    parser.add_argument("--classifier", default="ensemble", choices=["ensemble", "single-noisy"],
                        help="the shipped ensemble, or member 0 with logit noise (noise study)")
    parser.add_argument("--noise-std", type=real(0.0), default=2.0, help="logit noise std for single-noisy (default 2)")
    parser.add_argument("--weights", default=None,
                        help="ensemble weights file (default: the shipped ensemble); the session records its sha256")
    parser.add_argument("--steps", type=integer(1), default=20, help="step limit (default 20)")
    parser.add_argument("--plane-family", default="centre", choices=PLANE_FAMILIES,
                        help="retraction planes: the paper's half-planes through the tissue centre (default), "
                             "or free offsets (an extension)")
    parser.add_argument("--psm-urdf", default=None,
                        help="arm model for rendering and occlusion (default: the generated scenes/psm/psm.urdf)")


LOOP_OPTIONS = ("scene", "seed", "acq", "eps", "gamma", "prior_variance", "em_iterations", "em_tol", "em_accelerate",
                "sbhm_solver", "incision_preset", "classifier", "noise_std", "weights", "steps", "plane_family", "psm_urdf")
"""The options of :func:`add_loop_arguments` (what a new dissection is made of)."""


def settings_from_args(args: argparse.Namespace, mode: str) -> LoopSettings:
    """LoopSettings from the shared options, refusing those that would have no effect."""
    from bro_console.loop.settings import LoopSettings

    if ACQUISITIONS[args.acq].default_eps is None:
        refuse(args, ("eps",), f"with --acq {args.acq} (it has no eps)")
    if args.classifier != "single-noisy":
        refuse(args, ("noise_std",), f"with --classifier {args.classifier} (the logit noise is for single-noisy)")
    try:
        return LoopSettings(
            acquisition=args.acq, eps=args.eps, gamma=args.gamma, prior_variance=args.prior_variance,
            em_iterations=args.em_iterations, em_tol=args.em_tol, em_accelerate=args.em_accelerate,
            sbhm_solver=args.sbhm_solver, incision_preset=args.incision_preset,
            classifier=args.classifier, logit_noise_std=args.noise_std, max_steps=args.steps, mode=mode,
            plane_family=args.plane_family, seed=args.seed,
        )
    except ValueError as error:
        raise UsageError(str(error)) from error


def scene_config(args: argparse.Namespace) -> SceneConfig:
    """The SceneConfig of ``--scene`` (a preset or a scene TOML file); UsageError naming it if there is none."""
    from bro_console.sim.config import load_scene_config

    try:
        return load_scene_config(args.scene)
    except (ValueError, OSError) as error:
        raise option_error("--scene", args.scene, error) from error


def classifier_of(args: argparse.Namespace, settings: LoopSettings | None = None) -> tuple[Any, Path]:
    """The classifier of ``--weights`` (the shipped ensemble without it) for ``settings`` (default LoopSettings),
    and the file it came from; UsageError naming ``--weights`` if that is missing or not a compatible ensemble."""
    from bro_console.loop.settings import LoopSettings
    from bro_console.loop.composition import WeightsError, load_classifier
    from bro_console.perception.ensemble import SHIPPED_PATH

    try:
        classifier = load_classifier(LoopSettings() if settings is None else settings, args.weights)
    except WeightsError as error:
        if args.weights is None:  # the shipped file: the installation is at fault, not the command line
            raise CommandError(str(error)) from error
        raise option_error("--weights", args.weights, error) from error
    return classifier, SHIPPED_PATH if args.weights is None else Path(args.weights)


def simulation_inputs(args: argparse.Namespace, settings: LoopSettings) -> tuple[Any, Path]:
    """Check ``--scene`` and ``--psm-urdf`` and load ``--weights`` before anything is written.

    Returns the classifier and the weights file it came from (for the session row).
    """
    scene_config(args)
    if args.psm_urdf is not None and not Path(args.psm_urdf).is_file():
        raise UsageError(f"--psm-urdf {args.psm_urdf}: no such file")
    return classifier_of(args, settings)


def open_store(flag: str, path: str, create: bool) -> Any:
    """The SessionStore at ``path`` (named by option ``flag``); with ``create=False`` it must exist."""
    from bro_console.store import SessionStore

    try:
        return SessionStore(path, create=create)
    except (ValueError, OSError) as error:
        raise option_error(flag, path, error) from error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_loop_arguments(parser)
    parser.add_argument("--mode", default="autonomous", choices=["autonomous"],
                        help="headless runs are autonomous; use 'serve' to supervise")
    parser.add_argument("--session", default=None, help="SQLite session file to record into (created if missing)")
    parser.add_argument("--resume", type=integer(1), default=None, metavar="SESSION",
                        help="continue session SESSION of --session from its last committed step")
    parser.add_argument("--json", action="store_true", help="one JSON object per step and a final summary")
    parser.add_argument("--recorded", default=None, metavar="PATH",
                        help="run offline on a recording instead of the simulator, one frame per step (at most as "
                             "many steps as frames; nothing moves): a folder of depth frames with camera.json, or "
                             "a ROS 1 .bag, ROS 2 bag folder or .mcap file (with --camera-calibration)")
    parser.add_argument("--camera-calibration", default=None, help="camera -> scene 4x4 transform (.npy or JSON) of a bag")
    add_topic_arguments(parser)
    parser.add_argument("--arm", default="PSM1",
                        help="the PSM whose measured_js, jaw/measured_js and measured_cp a bag may hold "
                             "(recorded with the steps if present; default PSM1)")


RECORDING_OPTIONS = ("camera_calibration", *BAG_TOPIC_OPTIONS, "arm")
"""The options of ``--recorded``."""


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


def _loop(args: argparse.Namespace) -> Any:
    """The dissection loop asked for: resumed from ``--session`` or new (recorded there if given)."""
    from bro_console.loop.simulation import resume_simulated_loop, simulated_loop

    if args.resume is None:
        settings = settings_from_args(args, args.mode)
        if args.recorded is not None:
            return _recorded_loop(args, settings)
        refuse(args, RECORDING_OPTIONS, "without --recorded")
        classifier, weights = simulation_inputs(args, settings)
        store = None if args.session is None else open_store("--session", args.session, create=True)
        return simulated_loop(args.scene, args.seed, settings, store=store, classifier=classifier,
                              psm_urdf=args.psm_urdf, weights=weights)
    if args.session is None:
        raise UsageError(f"--resume {args.resume}: needs --session FILE, the session file to continue")
    refuse(args, (*LOOP_OPTIONS, "mode", "recorded", *RECORDING_OPTIONS), f"with --resume (session {args.resume} keeps the settings it was started with)")
    store = open_store("--session", args.session, create=False)
    try:
        return resume_simulated_loop(store, args.resume)
    except (LookupError, ValueError) as error:  # no such session, not a simulated one, weights changed (WeightsError)
        raise option_error("--resume", args.resume, error) from error


def _recorded_loop(args: argparse.Namespace, settings: LoopSettings) -> Any:
    """A new loop on the recording ``--recorded``, everything read and checked before the store opens."""
    from dataclasses import replace

    from bro_console.camera.recorded import RecordingError
    from bro_console.loop.recorded import recorded_loop, recorded_view
    from bro_console.robot.bag_psm import read_psm

    refuse(args, ("scene", "psm_urdf"), "with --recorded (the tissue and the arm are what was recorded)")
    bag = is_bag_recording(args)
    if not bag:
        refuse(args, ("arm",), "with --recorded DIR (a folder has no PSM topics)")
    frames = open_recording(args)
    try:
        view = recorded_view(frames, settings.max_steps)
        if bag:
            view = replace(view, psm=read_psm(args.recorded, args.arm, [frame.timestamp_s for frame in view.frames]))
    except (RecordingError, ValueError) as error:
        raise option_error("--recorded", args.recorded, error) from error
    classifier, weights = classifier_of(args, settings)
    store = None if args.session is None else open_store("--session", args.session, create=True)
    return recorded_loop(view, settings, source=recording_source(args, frames), store=store, classifier=classifier,
                         weights=weights)


def run(args: argparse.Namespace) -> int:
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    loop = _loop(args)
    if not args.json:
        what = f"dissection of {args.scene} (seed {args.seed})" if args.resume is None else "resumed dissection"
        if args.recorded is not None:
            what = f"offline dissection of the recording {args.recorded} ({loop.settings.max_steps} frames used)"
        where = f", session {loop.session_id} in {args.session}" if args.session is not None else ""
        print(f"{what}, {loop.query_points.shape[0]} query points, acquisition {loop.acquisition}{where}; "
              f"starting at step {loop.step_index}")
    records = []
    while not loop.finished and loop.step_index < loop.settings.max_steps:
        outcome = loop.step()
        if outcome.record is None:
            print(f"bro-console run: step {loop.step_index} not completed: {outcome.reason}", file=sys.stderr)
            break
        records.append(outcome.record)
        print(json.dumps(_step_json(outcome.record, loop.query_points)) if args.json else _step_line(outcome.record),
              flush=True)
    last = loop.last_record
    discs_left = None if last is None else last.metrics.discs_left
    limit = "end of the recording" if args.recorded is not None and loop.settings.max_steps < args.steps else "step limit"
    summary = {
        "summary": True, "session": loop.session_id, "steps": loop.step_index, "discs_left": discs_left,
        "complete": discs_left == 0, "seconds": sum(r.total_seconds for r in records),
        "reason": "all discs removed" if discs_left == 0 else (limit if loop.step_index >= loop.settings.max_steps else "interrupted"),
    }
    print(json.dumps(summary) if args.json else
          f"done: {summary['steps']} steps, discs left {discs_left} ({summary['reason']}), {summary['seconds']:.1f} s")
    loop.events.close()
    return 0 if discs_left == 0 or loop.step_index >= loop.settings.max_steps else 1
