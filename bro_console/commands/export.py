"""``bro-console export``: a stored session as a self-contained step-through demo (static viewer + recording)."""

from __future__ import annotations

import argparse

from bro_console.cli import UsageError, integer, option_error

HELP = "Export a stored simulated session as a static step-through demo that plays without Python."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session_file", help="SQLite session file")
    parser.add_argument("--session", type=integer(1), default=None, help="session id in the file (default: the last)")
    parser.add_argument("--out", required=True, help="output folder, e.g. static/demos/box/")
    parser.add_argument("-v", "--verbose", action="store_true", help="let the drawing server print its banner")


def run(args: argparse.Namespace) -> int:
    import contextlib
    import io

    from bro_console.console.export import export_demo

    # The drawing server (viser) prints a banner with its throw-away port: noise unless asked for.
    quiet = contextlib.nullcontext() if args.verbose else contextlib.redirect_stdout(io.StringIO())
    try:
        with quiet:
            demo = export_demo(args.session_file, args.out, args.session)
    except LookupError as error:
        raise option_error("--session", args.session, error) from error
    except (ValueError, OSError) as error:
        raise UsageError(str(error)) from error
    print(f"wrote {demo.steps} steps to {demo.folder} (recording {demo.recording_bytes / 1e6:.1f} MB); "
          f"serve the folder and open demo.html (second k of the timeline is step k)")
    return 0
