"""``bro-console export``: a stored session as a self-contained step-through demo (static viewer + recording)."""

from __future__ import annotations

import argparse
import sys

HELP = "Export a stored simulated session as a static step-through demo that plays without Python."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session_file", help="SQLite session file")
    parser.add_argument("--session", type=int, default=None, help="session id in the file (default: the last)")
    parser.add_argument("--out", required=True, help="output folder, e.g. static/demos/box/")
    parser.add_argument("--seconds-per-step", type=float, default=2.0, help="playback time per step (default 2)")


def run(args: argparse.Namespace) -> int:
    from bro_console.console.export import export_demo

    try:
        demo = export_demo(args.session_file, args.out, args.session, args.seconds_per_step)
    except (ValueError, LookupError, OSError) as error:
        print(f"export: {error}", file=sys.stderr)
        return 2
    print(f"wrote {demo.steps} steps to {demo.folder} (recording {demo.recording_bytes / 1e6:.1f} MB); "
          f"serve the folder and open demo.html")
    return 0
