"""``bro-console serve``: the operator console (viser) on a live dissection loop, or on a stored session."""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from bro_console.commands.run import add_loop_arguments, settings_from_args

HELP = "Serve the browser console: supervise a dissection on the simulator, or step through a stored session."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_loop_arguments(parser)
    parser.add_argument("--robot", default="sim", choices=["sim", "dvrk-emulator", "dvrk"],
                        help="sim: the simulator; dvrk-emulator: DvrkDriver over ROS 1 and the emulated PSM "
                             "(started here), with the simulator as camera and tissue; dvrk: a dVRK arm on the "
                             "ROS master of ROS_MASTER_URI with a RealSense (--camera-calibration) or a "
                             "recording (--recorded)")
    parser.add_argument("--arm", default="PSM1", help="dVRK arm namespace (--robot dvrk)")
    parser.add_argument("--camera-calibration", default=None,
                        help="camera -> scene 4x4 transform (.npy or JSON) for a RealSense (--robot dvrk)")
    parser.add_argument("--camera-serial", default=None, help="RealSense serial number (default: the first)")
    parser.add_argument("--recorded", default=None, metavar="DIR",
                        help="replay a folder of recorded depth frames as the camera (--robot dvrk), cycling")
    parser.add_argument("--mode", default="supervised", choices=["supervised", "autonomous"])
    parser.add_argument("--session", default=None, help="SQLite session file to record into")
    parser.add_argument("--replay", default=None, metavar="FILE", help="step through a stored session file instead")
    parser.add_argument("--replay-session", type=int, default=None, help="session id in --replay (default: the last)")
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default 127.0.0.1; use an SSH tunnel)")
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--exit-when-done", action="store_true", help="exit when the dissection ends (demos, tests)")


def _serve_replay(args: argparse.Namespace) -> int:
    from bro_console.console.app import Console
    from bro_console.console.replay import ReplayController
    from bro_console.loop.settings import LoopSettings
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection
    from bro_console.store import Replay, SessionStore

    store = SessionStore(args.replay, create=False)
    sessions = store.sessions()
    if not sessions:
        print(f"serve: {args.replay} holds no session", file=sys.stderr)
        return 2
    session_id = args.replay_session if args.replay_session is not None else sessions[-1].id
    stored = store.session(session_id)
    if "scene_seed" not in stored.info.settings or stored.info.query_points is None:
        print(f"serve: session {session_id} is not a simulated session; it cannot be drawn", file=sys.stderr)
        return 2
    replay = Replay(store, session_id)
    if len(replay) == 0:
        print(f"serve: session {session_id} has no steps", file=sys.stderr)
        return 2
    sim = SimulatedDissection.sample(load_scene_config(stored.info.scene), int(stored.info.settings["scene_seed"]))
    settings = LoopSettings.from_json(stored.info.settings["loop"])
    holder: dict = {}
    console = Console(on_command=lambda c: holder["controller"].on_command(c), host=args.host, port=args.port)
    controller = ReplayController(replay, console, np.asarray(stored.info.query_points), sim, settings.acquisition)
    holder["controller"] = controller
    console.show(controller.view(0))
    print(f"replaying session {session_id} ({len(replay)} steps) of {args.replay}; Ctrl-C to stop", flush=True)
    _wait_forever()
    return 0


def _camera(args: argparse.Namespace):
    """The frame source of ``--robot dvrk``: a recording (cycled) or a RealSense."""
    if args.recorded is not None:
        import itertools

        from bro_console.camera.recorded import RecordedFrames

        frames = RecordedFrames(args.recorded)
        order = itertools.cycle(range(len(frames)))
        return lambda: frames[next(order)]
    if args.camera_calibration is None:
        raise ValueError("--robot dvrk needs --camera-calibration FILE (RealSense) or --recorded DIR")
    from bro_console.camera.realsense import RealSenseCamera

    return RealSenseCamera.open(args.camera_calibration, serial=args.camera_serial).read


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


def run(args: argparse.Namespace) -> int:
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _interrupt_on_sigterm()
    try:
        if args.replay is not None:
            return _serve_replay(args)
        from bro_console.console.app import Console
        from bro_console.console.controller import ConsoleController
        from bro_console.loop.simulation import simulated_loop

        store = None
        if args.session is not None:
            from pathlib import Path

            from bro_console.store import SessionStore

            Path(args.session).parent.mkdir(parents=True, exist_ok=True)
            store = SessionStore(args.session)
        session: Any = None  # a RealDvrkSession or EmulatedDvrkSession: world, confirmation, listeners
        if args.robot == "dvrk":
            from bro_console.loop.real_dvrk import dvrk_loop

            session = dvrk_loop(_camera(args), settings_from_args(args, args.mode), store=store, arm=args.arm)
            loop = session.loop
        elif args.robot == "dvrk-emulator":
            from bro_console.loop.emulated_dvrk import emulated_dvrk_loop

            session = emulated_dvrk_loop(args.scene, args.seed, settings_from_args(args, args.mode), store=store)
            loop = session.loop
        else:
            loop = simulated_loop(args.scene, args.seed, settings_from_args(args, args.mode), store=store,
                                  psm_urdf=args.psm_urdf)
    except (ValueError, FileNotFoundError, LookupError, OSError, RuntimeError) as error:
        print(f"serve: {error}", file=sys.stderr)
        return 2
    holder: dict = {}
    console = Console(on_command=lambda c: holder["controller"].on_command(c), host=args.host, port=args.port)
    if session is not None:  # a dVRK: the world is observed (or the simulator's), incisions are confirmed
        controller = ConsoleController(loop, console, store=store, world=session.world,
                                       confirmation=session.confirmation)
        session.incision_listeners.append(lambda _points: controller.refresh_soon())
    else:
        controller = ConsoleController(loop, console, store=store)
    holder["controller"] = controller
    print(f"serving the {args.scene} scene (seed {args.seed}) in {args.mode} mode; Ctrl-C to stop", flush=True)
    controller.start()
    try:
        if args.exit_when_done:
            controller.join()
        else:
            _wait_forever()
    except KeyboardInterrupt:
        pass
    finally:
        if not loop.finished:
            loop.emergency_stop()  # never leave the arm moving when the console goes away
        console.stop()
        if session is not None and hasattr(session, "close"):
            session.close()
    return 0
