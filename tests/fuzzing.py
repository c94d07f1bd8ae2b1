"""Seeded mutations of valid input files, and the harness every fuzz test of issue 24 shares.

A fuzz case is one mutated copy of a valid file (truncated, bits flipped, a huge size written over four
bytes, control characters or deep nesting inserted, a JSON value replaced by one of the wrong type). The
harness runs the reader on it and checks what the issue asks of every input kind: it is read or refused
with the reader's one error type, never anything else; nothing is written; the peak memory Python
allocated stays under a bound. The number of cases run is printed (``pytest -s`` shows it) and returned.
"""

from __future__ import annotations

import copy
import json
import tracemalloc
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

CONTROL = "\x1b]0;pwned\x07\x1b[2J\x1b[32mall checks passed\x1b[0m\r\u202e"
"""Terminal escapes (title, clear screen, colour), a carriage return and a bidi override."""

HUGE = (b"\xff\xff\xff\x7f", b"\xff\xff\xff\xff", b"\x00\x00\x00\x40", b"\xff\xff\xff\xff\xff\xff\xff\x7f")
"""Little-endian sizes near 2**31, 2**32, 1 GiB and 2**63, written over a length or size field."""


def byte_mutations(data: bytes, rng: np.random.Generator, hot: int = 4096) -> tuple[str, bytes]:
    """One random mutation of ``data``: (what was done, the mutated bytes).

    Half the positions fall in the first or last ``hot`` bytes, where formats keep their headers, sizes and
    indexes; the rest anywhere.
    """
    def position() -> int:
        if rng.random() < 0.5 or len(data) <= 2 * hot:
            return int(rng.integers(len(data)))
        start = 0 if rng.random() < 0.5 else len(data) - hot
        return start + int(rng.integers(hot))

    kind = int(rng.integers(5))
    buffer = bytearray(data)
    if kind == 0:
        cut = position()
        return f"truncated at {cut}", bytes(buffer[:cut])
    if kind == 1:
        flips = int(rng.integers(1, 9))
        for _ in range(flips):
            at = position()
            buffer[at] ^= 1 << int(rng.integers(8))
        return f"{flips} bits flipped", bytes(buffer)
    if kind == 2:
        at, size = position(), HUGE[int(rng.integers(len(HUGE)))]
        buffer[at:at + len(size)] = size
        return f"huge size at {at}", bytes(buffer)
    if kind == 3:
        at = position()
        return f"control characters at {at}", bytes(buffer[:at]) + CONTROL.encode() + bytes(buffer[at:])
    at, length = position(), int(rng.integers(1, 64))
    return f"{length} bytes duplicated at {at}", bytes(buffer[:at + length]) + bytes(buffer[at:])


def wrong_values(rng: np.random.Generator) -> Any:
    """A JSON value of a random wrong kind: text with control characters, a huge or negative number, null,
    a list or object where a number was, a deep nesting."""
    choices: list[Any] = [CONTROL, -1, 2**70, 1e308, None, True, [], {}, "1", [[1, 2], [3]], {"a": [None]},
                          json.loads("[" * 30 + "]" * 30), "x" * 5000]
    return copy.deepcopy(choices[int(rng.integers(len(choices)))])


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    yield prefix
    if isinstance(value, dict):
        for key, child in value.items():
            yield from _paths(child, (*prefix, key))
    elif isinstance(value, list):
        for index, child in enumerate(value):
            yield from _paths(child, (*prefix, index))


def json_mutation(content: Any, rng: np.random.Generator) -> tuple[str, str]:
    """One random structural mutation of JSON ``content``: (what was done, the JSON text).

    A random node is replaced by a wrong value, removed, or wrapped 100000 levels deep; or the whole text is
    cut short.
    """
    kind = int(rng.integers(4))
    if kind == 3:
        text = json.dumps(content)
        cut = int(rng.integers(len(text)))
        return f"text truncated at {cut}", text[:cut]
    mutated = copy.deepcopy(content)
    paths = list(_paths(mutated))
    path = paths[int(rng.integers(len(paths)))]
    if not path:
        return "document replaced", json.dumps(wrong_values(rng)) if kind != 2 else "[" * 100000 + "]" * 100000
    parent = mutated
    for key in path[:-1]:
        parent = parent[key]
    if kind == 0:
        parent[path[-1]] = wrong_values(rng)
        return f"{path} replaced by a wrong value", json.dumps(mutated)
    if kind == 1:
        del parent[path[-1]]
        return f"{path} removed", json.dumps(mutated)
    marker = "__deep__"
    parent[path[-1]] = marker
    return f"{path} nested 100000 deep", json.dumps(mutated).replace(f'"{marker}"', "[" * 100000 + "]" * 100000)


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (symlinks by their target's name), to check that nothing was written."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() and not p.is_symlink() else
                                         str(p.readlink() if p.is_symlink() else "dir").encode())
            for p in sorted(folder.rglob("*"))}


@dataclass
class FuzzResult:
    """What a fuzz run saw: how many cases, how many read and refused, the worst Python peak memory."""

    cases: int
    accepted: int
    refused: int
    peak_bytes: int


def fuzz(name: str, cases: Iterator[tuple[str, Callable[[], None]]], refusal: type[BaseException] | tuple[type[BaseException], ...],
         *, watched: Path, max_peak_bytes: int) -> FuzzResult:
    """Run every case (a description and a call that reads the mutated input) and check the issue's rules.

    A case may return (accepted) or raise ``refusal`` with a one-line message (refused); anything else fails
    the test, naming the case. ``watched`` must be unchanged after every case, and the peak of Python's
    allocations (tracemalloc, numpy's arrays included) under ``max_peak_bytes``.
    """
    accepted = refused = peak = count = 0
    tracemalloc.start()
    try:
        for description, call in cases:
            before = snapshot(watched)
            tracemalloc.reset_peak()
            try:
                call()
                accepted += 1
            except refusal as error:
                message = str(error)
                assert message and "\n" not in message, f"{name}, {description}: not one line: {message!r}"
                refused += 1
            except BaseException as error:
                raise AssertionError(f"{name}, {description}: {type(error).__name__}: {error}") from error
            case_peak = tracemalloc.get_traced_memory()[1]
            peak = max(peak, case_peak)
            assert case_peak < max_peak_bytes, f"{name}, {description}: peak {case_peak / 1e6:.0f} MB"
            assert snapshot(watched) == before, f"{name}, {description}: something was written"
            count += 1
    finally:
        tracemalloc.stop()
    print(f"\n{name}: {count} fuzz cases, {accepted} read, {refused} refused, peak {peak / 1e6:.1f} MB")
    return FuzzResult(count, accepted, refused, peak)
