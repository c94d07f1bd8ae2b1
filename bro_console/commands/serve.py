"""``bro-console serve``: the operator console (viser) on a live dissection loop, or on a stored session."""

from __future__ import annotations

import argparse
import errno
import sys
from pathlib import Path
from typing import Any

import numpy as np

from bro_console.cli import PORT, CommandError, UsageError, integer, option_error, real, refuse
from bro_console.commands._recording import BAG_TOPIC_OPTIONS, add_topic_arguments, is_bag_recording, open_recording
from bro_console.console.rules import MIN_DWELL_S, STALL_STEPS
from bro_console.commands.run import (LOOP_OPTIONS, add_loop_arguments, classifier_of, open_store, scene_config,
                                      settings_from_args, simulation_inputs)

HELP = "Serve the browser console: supervise a dissection on the simulator, or step through a stored session."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_loop_arguments(parser)
    parser.add_argument("--robot", default="sim", choices=["sim", "dvrk-emulator", "dvrk"],
                        help="sim: the simulator; dvrk-emulator: DvrkDriver over ROS 1 and the emulated PSM "
                             "(started here), with the simulator as camera and tissue; dvrk: a dVRK arm on the "
                             "ROS master of ROS_MASTER_URI (--calibration) with a RealSense or a recording "
                             "(--recorded)")
    parser.add_argument("--arm", default="PSM1", help="dVRK arm namespace (--robot dvrk)")
    parser.add_argument("--calibration", default=None, metavar="FILE",
                        help="registration file from 'bro-console calibrate': camera_to_scene and the arm's "
                             "scene_from_arm; required with --robot dvrk; optional with --robot dvrk-emulator "
                             "(default: the simulator's camera pose and the model's arm placement)")
    parser.add_argument("--camera-calibration", default=None,
                        help="deprecated for a RealSense (--calibration holds the camera pose): a hand-made camera "
                             "-> scene 4x4 transform (.npy or JSON), still read; the camera pose of a bag")
    parser.add_argument("--camera-serial", default=None, help="RealSense serial number (default: the first)")
    parser.add_argument("--recorded", default=None, metavar="PATH",
                        help="replay a recording as the camera (--robot dvrk), cycling: a folder of depth frames, "
                             "or a ROS 1 .bag, ROS 2 bag folder or .mcap file (with --camera-calibration)")
    add_topic_arguments(parser)
    parser.add_argument("--mode", default="supervised", choices=["supervised", "autonomous"])
    parser.add_argument("--session", default=None, help="SQLite session file to record into")
    parser.add_argument("--replay", default=None, metavar="FILE", help="step through a stored session file instead")
    parser.add_argument("--replay-session", type=integer(1), default=None, help="session id in --replay (default: the last)")
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1; use an SSH tunnel)")
    parser.add_argument("--port", type=PORT, default=8080,
                        help="TCP port (default 8080); it must be free, or 0 for any free port")
    parser.add_argument("--exit-when-done", action="store_true", help="exit when the dissection ends (demos, tests)")
    parser.add_argument("--no-viewers", action="store_true",
                        help="admit operators only: a browser without an operator session gets the login page")
    parser.add_argument("--min-dwell", type=real(0.0), default=None, metavar="SECONDS",
                        help="how long a tab must have shown a proposal before it may approve or skip it "
                             f"(default {MIN_DWELL_S:g} s; Approve counts down meanwhile)")
    parser.add_argument("--stall-steps", type=integer(1), default=None, metavar="N",
                        help="after N steps in a row that cut nothing the console says the dissection is not "
                             f"progressing (default {STALL_STEPS})")


CAMERA_OPTIONS = ("camera_calibration", "camera_serial", "recorded", *BAG_TOPIC_OPTIONS)
"""The options of ``--robot dvrk``'s camera."""


def _check_port(host: str, port: int) -> None:
    """UsageError unless ``port`` is free on ``host`` (viser would silently take the next one); 0 is any free port."""
    import socket

    if port == 0:
        return
    try:
        addresses = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as error:
        raise option_error("--host", host, error.strerror or str(error)) from error
    for family, kind, proto, _, address in addresses:
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds: TIME_WAIT is free
            try:
                probe.bind(address)
            except OSError as error:
                if error.errno == errno.EADDRINUSE:
                    raise UsageError(f"--port {port}: already in use on {host} (another console?); choose another "
                                     f"port, or --port 0 for any free one") from error
                raise UsageError(f"--port {port}: cannot listen on {host} ({error.strerror})") from error


def _console(args: argparse.Namespace, on_command: Any) -> Any:
    """The console's server on ``--host``/``--port``, after printing its URL (with the port actually bound)."""
    from bro_console.console.app import Console

    console = Console(on_command=on_command, host=args.host, port=args.port, print_url=False,
                      viewers=not args.no_viewers,
                      min_dwell_s=MIN_DWELL_S if args.min_dwell is None else args.min_dwell)
    if args.port != 0 and console.port != args.port:  # taken between the check and the start
        console.stop()
        raise CommandError(f"--port {args.port}: taken by another program while the console started")
    print(f"bro-console operator URL (keep it private): {console.url}", flush=True)
    return console


def _serve_replay(args: argparse.Namespace) -> int:
    from bro_console.console.replay import ReplayController
    from bro_console.loop.settings import LoopSettings
    from bro_console.loop.scene_surface import stored_session_surface
    from bro_console.store import Replay

    refuse(args, (*LOOP_OPTIONS, "robot", "arm", "calibration", *CAMERA_OPTIONS, "mode", "session", "exit_when_done",
                  "min_dwell", "stall_steps"),
           "with --replay (a stored session is shown as it was recorded)")
    store = open_store("--replay", args.replay, create=False)
    sessions = store.sessions()
    if not sessions:
        raise UsageError(f"--replay {args.replay}: holds no session")
    session_id = args.replay_session if args.replay_session is not None else sessions[-1].id
    try:
        stored = store.session(session_id)
    except LookupError as error:
        raise option_error("--replay-session", session_id, error) from error
    if "scene_seed" not in stored.info.settings or stored.info.query_points is None:
        raise UsageError(f"--replay {args.replay}: session {session_id} is not a simulated session; it cannot be drawn")
    replay = Replay(store, session_id)
    if len(replay) == 0:
        raise UsageError(f"--replay {args.replay}: session {session_id} has no steps")
    _check_port(args.host, args.port)
    _interrupt_on_sigterm()
    scene = stored_session_surface(stored.info.scene, int(stored.info.settings["scene_seed"]))
    settings = LoopSettings.from_json(stored.info.settings["loop"])
    holder: dict = {}
    console = _console(args, lambda c: holder["controller"].on_command(c))
    controller = ReplayController(replay, console, np.asarray(stored.info.query_points), scene, settings.acquisition)
    holder["controller"] = controller
    console.show(controller.view(0))
    print(f"replaying session {session_id} ({len(replay)} steps) of {args.replay}; Ctrl-C to stop", flush=True)
    _wait_forever()
    return 0


def check_robot_options(args: argparse.Namespace) -> None:
    """Refuse the options that do not apply to ``--robot``."""
    refuse(args, ("replay_session",), "without --replay")
    if args.robot == "sim":
        refuse(args, ("arm", "calibration", *CAMERA_OPTIONS), "with --robot sim (they are for --robot dvrk)")
        return
    because = f"with --robot {args.robot}"
    refuse(args, ("psm_urdf",), f"{because} (the arm model is for --robot sim)")
    if args.robot == "dvrk-emulator":
        refuse(args, ("arm", *CAMERA_OPTIONS), f"{because} (it emulates PSM1 and observes the simulator)")
        return
    refuse(args, ("scene",), f"{because} (the tissue is what the camera sees)")
    if args.recorded is not None:
        refuse(args, ("camera_serial",), "with --recorded (it is for a RealSense)")
        is_bag_recording(args)
    else:
        refuse(args, BAG_TOPIC_OPTIONS, "without a bag (--recorded)")
    if args.camera_calibration is not None and not Path(args.camera_calibration).is_file():
        raise UsageError(f"--camera-calibration {args.camera_calibration}: no such file")
    if args.calibration is None:
        raise UsageError("--robot dvrk needs --calibration FILE (measure it with 'bro-console calibrate'): without "
                         "it the arm would be commanded in an assumed frame; nothing was started")


def _registration(args: argparse.Namespace) -> Any:
    """The registration of ``--calibration`` (None without it); UsageError naming the flag if unusable."""
    if args.calibration is None:
        return None
    from bro_console.registration.calibration import CalibrationError, load_registration

    try:
        registration = load_registration(args.calibration)
    except CalibrationError as error:
        raise option_error("--calibration", args.calibration, error) from error
    arm = args.arm if args.robot == "dvrk" else "PSM1"
    if registration.arm != arm:
        raise UsageError(f"--calibration {args.calibration}: measured for {registration.arm}, not {arm}")
    return registration


def camera_source(args: argparse.Namespace, registration: Any) -> Any:
    """The frame source of ``--robot dvrk``: a recording (cycled) or a RealSense posed by ``registration``
    (or, deprecated, by ``--camera-calibration``)."""
    if args.recorded is not None:
        import itertools

        frames = open_recording(args)
        order = itertools.cycle(range(len(frames)))
        return lambda: frames[next(order)]
    try:
        from bro_console.camera.realsense import RealSenseCamera

        pose = registration.camera_to_scene
        if args.camera_calibration is not None:
            print("bro-console serve: warning: --camera-calibration is deprecated for a RealSense: its hand-made "
                  "camera_to_scene is used instead of the measured one of --calibration (omit it to use that)",
                  file=sys.stderr, flush=True)
            pose = args.camera_calibration
        return RealSenseCamera.open(pose, serial=args.camera_serial).read
    except ImportError as error:
        raise CommandError(f"a RealSense needs pyrealsense2 ({error})") from error
    except ValueError as error:  # an unreadable calibration
        raise option_error("--camera-calibration", args.camera_calibration, error) from error


def _interrupt_on_sigterm() -> None:
    """Turn SIGTERM into KeyboardInterrupt so the clean-up (e-stop, child processes) always runs."""
    import signal

    def interrupt(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupt)


def _wait_forever() -> None:
    import threading

    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass


def _session(args: argparse.Namespace) -> tuple[Any, Any, Any, Any]:
    """(loop, store or None, dVRK session or None, registration or None) of ``--robot``, everything checked
    before the store opens."""
    settings = settings_from_args(args, args.mode)
    classifier: Any = None
    weights: Path | None = None
    camera: Any = None
    registration = _registration(args)
    if args.robot == "sim":
        classifier, weights = simulation_inputs(args, settings)
    else:
        classifier, weights = classifier_of(args, settings)
        if args.robot == "dvrk":
            camera = camera_source(args, registration)
        else:
            scene_config(args)
    _check_port(args.host, args.port)
    _interrupt_on_sigterm()  # from here on, child processes and the arm need the clean-up
    store = None if args.session is None else open_store("--session", args.session, create=True)
    if args.robot == "sim":
        from bro_console.loop.simulation import simulated_loop

        loop = simulated_loop(args.scene, args.seed, settings, store=store, classifier=classifier,
                              psm_urdf=args.psm_urdf, weights=weights)
        return loop, store, None, None
    session: Any  # a RealDvrkSession or EmulatedDvrkSession: the loop and its world
    try:
        if args.robot == "dvrk":
            from bro_console.loop.real_dvrk import dvrk_loop

            session = dvrk_loop(camera, settings, store=store, arm=args.arm, classifier=classifier, weights=weights,
                                scene_from_arm=registration.scene_from_arm)
        else:
            from bro_console.loop.emulated_dvrk import emulated_dvrk_loop

            session = emulated_dvrk_loop(args.scene, args.seed, settings, store=store, classifier=classifier,
                                         weights=weights, registration=registration)
    except (ImportError, OSError, RuntimeError, ValueError) as error:  # no ROS master, no arm, no tissue in view
        raise CommandError(f"--robot {args.robot}: {error}") from error
    return session.loop, store, session, registration


def run(args: argparse.Namespace) -> int:
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.replay is not None:
        return _serve_replay(args)
    check_robot_options(args)
    from bro_console.console.controller import ConsoleController
    from bro_console.loop.runner import LoopRunner

    loop, store, session, registration = _session(args)
    holder: dict = {}
    console = None
    controller = None
    try:
        console = _console(args, lambda c: holder["controller"].on_command(c))
        if session is not None:  # a dVRK: the world is observed (or the simulator's); the operator cuts
            runner = LoopRunner(loop, store, world=session.world, registration=registration,
                                check_registration=args.robot == "dvrk")
        else:
            runner = LoopRunner(loop, store)
        controller = ConsoleController(runner, console,
                                       stall_steps=STALL_STEPS if args.stall_steps is None else args.stall_steps)
        holder["controller"] = controller
        where = f"the {args.scene} scene (seed {args.seed})" if args.robot != "dvrk" else f"the dVRK arm {args.arm}"
        print(f"serving {where} in {args.mode} mode; Ctrl-C to stop", flush=True)
        controller.start()
        if args.exit_when_done:
            controller.join()
        else:
            _wait_forever()
    except KeyboardInterrupt:
        pass
    finally:
        if not loop.finished:
            loop.emergency_stop()  # never leave the arm moving when the console goes away
        if controller is not None:
            controller.close()
        if console is not None:
            console.stop()
        if session is not None and hasattr(session, "close"):
            session.close()
    return 0
