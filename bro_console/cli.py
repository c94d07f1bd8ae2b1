"""The ``bro-console`` command line.

Each subcommand lives in its own module under :mod:`bro_console.commands`; a module named
``dvrk_emulator`` is the subcommand ``dvrk-emulator``. A command module exposes ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only when their command
is chosen (or for ``--help``), so ``bro-console --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

from bro_console import __version__, commands


def _command_modules() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(commands.__path__) if not m.name.startswith("_"))


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with one sub-parser per command module."""
    parser = argparse.ArgumentParser(
        prog="bro-console",
        description="Supervised tissue-attachment mapping: SBHM + Bayesian Retraction Optimization.",
    )
    parser.add_argument("--version", action="version", version=f"bro-console {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in _command_modules():
        module = importlib.import_module(f"bro_console.commands.{module_name}")
        command = sub.add_parser(
            module_name.replace("_", "-"), help=module.HELP, description=module.HELP
        )
        module.add_arguments(command)
        command.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bro-console`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return int(args._run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
