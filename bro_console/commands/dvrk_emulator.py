"""``bro-console dvrk-emulator``: an emulated dVRK PSM on the CRTK topics of a ROS 1 master."""

from __future__ import annotations

import argparse
import signal
import threading

from bro_console.cli import CommandError, real

HELP = "Run an emulated dVRK PSM speaking CRTK topics (ROS 1; needs ROS_MASTER_URI and a running master)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arm", default="PSM1", help="arm namespace (default PSM1)")
    parser.add_argument("--rate", type=real(above=0.0), default=100.0, help="state publishing rate in Hz (default 100)")
    parser.add_argument("--max-speed", type=real(above=0.0), default=0.05,
                        help="tool-tip speed along move_cp lines, m/s (default 0.05)")
    parser.add_argument("--jaw-speed", type=real(above=0.0), default=2.0, help="jaw speed, rad/s (default 2.0)")


def run(args: argparse.Namespace) -> int:
    from bro_console.robot.emulator import EmulatorConfig, run_emulator

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    config = EmulatorConfig(max_speed_m_s=args.max_speed, jaw_speed_rad_s=args.jaw_speed)
    try:
        run_emulator(args.arm, rate_hz=args.rate, config=config, stop=stop, on_ready=lambda: print(
            f"dvrk-emulator: ready, serving /{args.arm}/ at {args.rate:g} Hz (Ctrl-C to stop)", flush=True))
    except RuntimeError as error:  # no ROS master, or rospy missing
        raise CommandError(str(error)) from error
    return 0
