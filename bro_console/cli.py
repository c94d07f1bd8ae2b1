"""The ``bro-console`` command line.

Each subcommand lives in its own module under :mod:`bro_console.commands`; a module named
``dvrk_emulator`` is the subcommand ``dvrk-emulator``. A command module exposes ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported only when their command
is chosen (or for ``--help``), so ``bro-console --help`` stays fast.

How every command fails (issue 14), implemented here once:

- a mistake in the command line or in what it names (a bad value, a missing file, an option that does
  not apply) is a :class:`UsageError`: exit code 2;
- a failure while running is a :class:`CommandError` (or any other exception): exit code 1;
- either way stderr gets one line, ``bro-console <command>: <message>``, and no traceback unless
  ``--debug`` (before or after the command) or ``BRO_CONSOLE_DEBUG=1``;
- output to a closed pipe (``... | head``) ends quietly with exit code 0.

Numeric options are checked while parsing (:func:`integer`, :func:`real`, :data:`SEED`, :data:`PORT`), so
a bad value is refused, naming the flag and the value, before anything is read or written. An option
that does not apply to what was asked is refused with :func:`refuse`, never silently ignored.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import pkgutil
import sys
import traceback
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

from bro_console import __version__, commands

DEBUG_ENV = "BRO_CONSOLE_DEBUG"
"""Set to 1 to get the traceback of every failure (like ``--debug``)."""


class UsageError(Exception):
    """The user's mistake (bad value, missing file, option that does not apply): exit code 2.

    The message is in the user's terms: it names the flag and repeats the value given.
    """


class CommandError(Exception):
    """A failure while the command ran (not a mistake in its command line): exit code 1."""


class _ParseError(UsageError):
    """An argparse error, raised by the parser named ``prog`` (main prints it with that prefix)."""

    def __init__(self, prog: str, message: str) -> None:
        super().__init__(message)
        self.prog = prog


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage block), raised to :func:`main`."""

    def error(self, message: str) -> NoReturn:
        raise _ParseError(self.prog, message.removeprefix("argument "))


# ---- argparse types: every numeric option refuses out-of-range and non-finite values -----------------

def integer(minimum: int, maximum: int | None = None, note: str = "") -> Callable[[str], int]:
    """An argparse ``type``: an integer in [minimum, maximum] (no upper bound for None)."""
    wanted = f"an integer >= {minimum}" if maximum is None else f"an integer in {minimum}..{maximum}"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < minimum or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"expected {wanted}{note}, got {text!r}")
        return value

    parse.__name__ = "integer"
    return parse


def real(minimum: float | None = None, *, above: float | None = None,
         maximum: float | None = None) -> Callable[[str], float]:
    """An argparse ``type``: a finite number >= ``minimum``, > ``above`` and <= ``maximum`` (each optional)."""
    bounds = [f"{sign} {bound:g}" for sign, bound in ((">=", minimum), (">", above), ("<=", maximum)) if bound is not None]
    wanted = "a finite number" + (f" {' and '.join(bounds)}" if bounds else "")

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and (minimum is None or value >= minimum) and (above is None or value > above)
                and (maximum is None or value <= maximum)):
            raise argparse.ArgumentTypeError(f"expected {wanted}, got {text!r}")
        return value

    parse.__name__ = "number"
    return parse


SEED = integer(0, 2**63 - 1)
"""argparse type of a seed: 0 <= seed < 2**63 (what the session store keeps)."""

PORT = integer(0, 65535, note=" (0: any free port)")
"""argparse type of a TCP port; 0 asks for any free one."""


# ---- options that do not apply -----------------------------------------------------------------------

def _shown(value: Any) -> str:
    """A value as the user typed it (a list as "a,b")."""
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value)
    return str(value)


def _given(args: argparse.Namespace, dests: Sequence[str]) -> list[str]:
    """How each of ``dests`` whose value differs from its default was given, e.g. ``["--scene cylinder"]``."""
    options = options_of(args)
    found = []
    for dest in dests:
        action, value = options[dest], getattr(args, dest)
        if value != action.default:
            flag = action.option_strings[0] if action.option_strings else dest
            if isinstance(action, argparse.BooleanOptionalAction):
                flag = action.option_strings[0 if value else 1]  # --x or --no-x
            found.append(flag if action.nargs == 0 else f"{flag} {_shown(value)}")
    return found


def refuse(args: argparse.Namespace, dests: Sequence[str], context: str) -> None:
    """Raise a UsageError if any option in ``dests`` was given: it has no effect in ``context``.

    Example: ``refuse(args, ("scene", "seed"), "with --resume (a resumed session keeps its own)")``.
    """
    found = _given(args, dests)
    if found:
        verb = "has" if len(found) == 1 else "have"
        raise UsageError(f"{', '.join(found)} {verb} no effect {context}")


def option_error(flag: str, value: Any, error: BaseException | str) -> UsageError:
    """``--flag VALUE: reason``: a UsageError about one option's value.

    A leading ``"name: "`` in ``error`` (the library's name of the same thing) is dropped.
    """
    reason = str(error)
    head, sep, rest = reason.partition(": ")
    if sep and " " not in head:
        reason = rest
    return UsageError(f"{flag} {_shown(value)}: {reason}")


# ---- the parser and the entry point ----------------------------------------------------------------

def command_modules() -> list[str]:
    """The names of the command modules in :mod:`bro_console.commands` (one sub-command each)."""
    return sorted(m.name for m in pkgutil.iter_modules(commands.__path__) if not m.name.startswith("_"))


def _add_debug(parser: argparse.ArgumentParser) -> None:
    """``--debug`` on ``parser`` and on every sub-parser below it (so it may follow any command)."""
    parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help=f"print the traceback of a failure (or set {DEBUG_ENV}=1)")
    for child in subcommands(parser).values():
        _add_debug(child)


def parser_actions(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    """Every option and positional argument of ``parser``, in the order they were added.

    argparse offers no public accessor; this is the one place that reads its ``_actions`` list.
    """
    return list(parser._actions)


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """The sub-parsers of ``parser`` by command name ({} for a parser without sub-commands)."""
    found: dict[str, argparse.ArgumentParser] = {}
    for action in parser_actions(parser):
        if isinstance(action, argparse._SubParsersAction):
            found.update(action.choices)
    return found


def command_of(args: argparse.Namespace) -> Callable[[argparse.Namespace], int | None]:
    """The ``run`` function of the command that parsed ``args`` (set by :func:`build_parser`)."""
    run: Callable[[argparse.Namespace], int | None] = args._run
    return run


def options_of(args: argparse.Namespace) -> dict[str, argparse.Action]:
    """The options of the command that parsed ``args``, by destination (set by :func:`build_parser`)."""
    options: dict[str, argparse.Action] = args._options
    return options


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with one sub-parser per command module."""
    parser = _Parser(
        prog="bro-console",
        description="Supervised tissue-attachment mapping: SBHM + Bayesian Retraction Optimization.",
    )
    parser.add_argument("--version", action="version", version=f"bro-console {__version__}")
    parser.add_argument("--debug", action="store_true", help=f"print the traceback of a failure (or set {DEBUG_ENV}=1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in command_modules():
        module = importlib.import_module(f"bro_console.commands.{module_name}")
        command = sub.add_parser(
            module_name.replace("_", "-"), help=module.HELP, description=module.HELP
        )
        module.add_arguments(command)
        command.set_defaults(_run=module.run, _options={a.dest: a for a in parser_actions(command)})
        _add_debug(command)
    return parser


def _quiet_stdout() -> None:
    """After a broken pipe: send what is left of stdout to /dev/null, so the exit flush cannot fail."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # no file descriptor behind sys.stdout (captured in tests)
        pass


def _fail(prog: str, error: BaseException, debug: bool, message: str | None = None) -> None:
    """Print the one stderr line of a failure (after its traceback with ``debug``)."""
    if debug:
        traceback.print_exception(error)
    text = " ".join((message or str(error) or type(error).__name__).split())
    print(f"{prog}: {text}", file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bro-console`` console script; returns the exit code (module docstring)."""
    debug = os.environ.get(DEBUG_ENV, "") not in ("", "0")
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except _ParseError as error:
        _fail(error.prog, error, debug)
        return 2
    if args.command is None:
        parser.print_help()
        return 0
    prog = f"bro-console {args.command}"
    debug = debug or args.debug
    try:
        code = int(command_of(args)(args) or 0)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        _quiet_stdout()
        return 0
    except UsageError as error:
        _fail(prog, error, debug)
        return 2
    except CommandError as error:
        _fail(prog, error, debug)
        return 1
    except KeyboardInterrupt as error:
        _fail(prog, error, debug, "interrupted")
        return 130
    except Exception as error:  # a failure nobody anticipated: still one line, the traceback on request
        _fail(prog, error, debug, f"{type(error).__name__}: {error} (--debug shows the traceback)")
        return 1


if __name__ == "__main__":
    # Run through the imported module, so that the commands' ``from bro_console.cli import UsageError``
    # names the class this main catches (``python -m`` would otherwise load this file twice).
    from bro_console.cli import main as _main

    sys.exit(_main())
