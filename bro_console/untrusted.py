"""Reading files someone else made (session stores, calibrations, recordings): bounded and checked first.

Labs exchange these files, so every reader treats them as untrusted (issue 24):

- a size is checked before anything is read, decompressed or decoded (:func:`read_bounded`,
  :func:`check_npy_header`, :func:`check_image_size`);
- JSON has a size and a nesting-depth limit, checked on the text before it is parsed (:func:`parse_json`);
  Python's parser recurses once per level, so a deep file would otherwise end in a RecursionError;
- a file inside a recording folder must be a regular file directly in that folder, not a symlink
  (:func:`folder_member`): the console often runs as root on a lab PC;
- text from a file is printed with its control characters escaped (:func:`printable`), so escape sequences
  stored in a session cannot retitle or clear the operator's terminal.

Every refusal is an :class:`UntrustedInputError` (a ValueError) whose message is one line naming the file.
"""

from __future__ import annotations

import json
import os
import re
import stat
import tokenize
import unicodedata
from pathlib import Path
from typing import IO, Any

import numpy as np

MAX_JSON_BYTES = 16 * 2**20
"""Largest JSON document read from a file (a calibration or camera.json is a few kB)."""

MAX_JSON_DEPTH = 32
"""Deepest nesting of arrays and objects accepted in JSON (the deepest file of this tool nests 4)."""

MAX_IMAGE_PIXELS = 40_000_000
"""Largest image accepted (width x height), checked on the header before decoding (a RealSense frame is 0.9 M)."""

_MAX_NPY_HEADER = 10000
"""numpy's own limit on a .npy header (``max_header_size``), checked here before the header is read."""

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
_NOT_BRACKET = re.compile(r"[^\[\]{}]")


class UntrustedInputError(ValueError):
    """A file handed to the tool is too large, too deep, of the wrong kind or outside its folder."""


def json_depth(text: str) -> int:
    """Deepest nesting of ``[``/``{`` in JSON ``text``, brackets inside strings not counted (linear time)."""
    brackets = _NOT_BRACKET.sub("", _STRING.sub("", text))
    if not brackets:
        return 0
    steps = np.frombuffer(brackets.encode("ascii"), np.uint8)
    depth = np.cumsum(np.where((steps == ord("[")) | (steps == ord("{")), 1, -1))
    return int(depth.max())


def parse_json(text: str | bytes, what: str, *, max_bytes: int = MAX_JSON_BYTES,
               max_depth: int = MAX_JSON_DEPTH) -> Any:
    """``json.loads(text)`` after checking its size and nesting; UntrustedInputError naming ``what``.

    NaN and Infinity are refused too (they are not JSON).
    """
    if len(text) > max_bytes:
        raise UntrustedInputError(f"{what} is {len(text)} bytes of JSON; the limit is {max_bytes}")
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as error:
            raise UntrustedInputError(f"{what} is not UTF-8 text: {error}") from None
    if (depth := json_depth(text)) > max_depth:
        raise UntrustedInputError(f"{what} nests JSON {depth} levels deep; the limit is {max_depth}")

    def refuse_constant(name: str) -> Any:
        raise ValueError(f"{name} is not JSON")

    try:
        return json.loads(text, parse_constant=refuse_constant)
    except (ValueError, RecursionError) as error:
        raise UntrustedInputError(f"{what} is not JSON: {error}") from None


def read_bounded(path: str | Path, max_bytes: int) -> bytes:
    """The bytes of the regular file ``path``, refused (before reading) if it is larger than ``max_bytes``."""
    path = Path(path)
    try:
        with path.open("rb") as file:
            info = os.fstat(file.fileno())
            if not stat.S_ISREG(info.st_mode):
                raise UntrustedInputError(f"{path} is not a regular file")
            if info.st_size > max_bytes:
                raise UntrustedInputError(f"{path} is {info.st_size} bytes; the limit is {max_bytes}")
            data = file.read(max_bytes + 1)
    except OSError as error:
        raise UntrustedInputError(f"{path} cannot be read: {error.strerror or error}") from None
    if len(data) > max_bytes:
        raise UntrustedInputError(f"{path} grew past {max_bytes} bytes while it was read")
    return data


def read_json(path: str | Path, *, max_bytes: int = MAX_JSON_BYTES, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """A JSON file, its size checked before reading and its depth before parsing (:func:`parse_json`)."""
    return parse_json(read_bounded(path, max_bytes), str(path), max_bytes=max_bytes, max_depth=max_depth)


def check_npy_header(file: IO[bytes], available: int, what: str) -> None:
    """Check the ``.npy`` header at ``file``'s position before numpy allocates what it declares.

    The data it declares (prod(shape) x itemsize) must fit the ``available`` bytes after the header, and its
    dtype must hold no Python objects. Leaves ``file`` at the start of the header again.
    """
    start = file.tell()
    try:
        version = np.lib.format.read_magic(file)
        if version not in ((1, 0), (2, 0)):
            raise ValueError(f"format version {version} is not 1.0 or 2.0")
        size_field = file.read(2 if version == (1, 0) else 4)
        header_length = int.from_bytes(size_field, "little")
        if header_length > min(available, _MAX_NPY_HEADER):
            raise ValueError(f"its header declares {header_length} bytes")
        file.seek(start + 8)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(file)
    except (ValueError, OSError, EOFError, SyntaxError, TypeError, tokenize.TokenError, MemoryError) as error:
        raise UntrustedInputError(f"{what} is not a readable .npy array: {error}") from None
    data_bytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
    header_bytes = file.tell() - start
    file.seek(start)
    if dtype.hasobject:
        raise UntrustedInputError(f"{what} holds Python objects; only numeric arrays are read")
    if data_bytes > available - header_bytes:
        raise UntrustedInputError(f"{what} declares {data_bytes} bytes of data in {available} bytes")


def regular_file_size(path: str | Path, max_bytes: int) -> int:
    """The size of the regular file ``path`` (not read); UntrustedInputError if it is not one or is larger
    than ``max_bytes``."""
    path = Path(path)
    try:
        info = path.stat()
    except OSError as error:
        raise UntrustedInputError(f"{path} cannot be read: {error.strerror or error}") from None
    if not stat.S_ISREG(info.st_mode):
        raise UntrustedInputError(f"{path} is not a regular file")
    if info.st_size > max_bytes:
        raise UntrustedInputError(f"{path} is {info.st_size} bytes; the limit is {max_bytes}")
    return info.st_size


def read_npy(path: str | Path, max_bytes: int) -> np.ndarray:
    """A ``.npy`` file of at most ``max_bytes``, its header checked before any data is allocated."""
    path = Path(path)
    size = regular_file_size(path, max_bytes)
    try:
        with path.open("rb") as file:
            check_npy_header(file, size, str(path))
            return np.lib.format.read_array(file, allow_pickle=False)
    except UntrustedInputError:
        raise
    except (ValueError, OSError, EOFError) as error:
        raise UntrustedInputError(f"{path} is not a readable .npy array: {error}") from None


def check_image_size(image: Any, what: str, max_pixels: int = MAX_IMAGE_PIXELS) -> None:
    """Refuse a PIL image (opened, not yet loaded: only its header was read) larger than ``max_pixels``."""
    width, height = image.size
    if width * height > max_pixels:
        raise UntrustedInputError(f"{what} declares {width} x {height} pixels; the limit is {max_pixels}")


def folder_member(folder: Path, path: Path) -> Path:
    """``path`` if it is a regular file directly inside ``folder`` and not a symlink; else UntrustedInputError.

    Checked with ``lstat`` on the name itself, so a link to a file elsewhere on the machine is never followed.
    """
    if path.parent != folder:
        raise UntrustedInputError(f"{path} is not directly inside the folder {folder}")
    try:
        info = path.lstat()
    except OSError as error:
        raise UntrustedInputError(f"{path} cannot be read: {error.strerror or error}") from None
    if stat.S_ISLNK(info.st_mode):
        raise UntrustedInputError(f"{path} is a symbolic link; a recording folder must hold its own files")
    if not stat.S_ISREG(info.st_mode):
        raise UntrustedInputError(f"{path} is not a regular file")
    return path


def printable(text: object) -> str:
    """``str(text)`` with every control or format character (terminal escapes, bidi overrides) escaped as
    ``\\xNN`` / ``\\uNNNN``, so text from a file cannot drive the terminal it is printed on."""
    return "".join(
        char if unicodedata.category(char) not in ("Cc", "Cf", "Cs", "Co", "Cn") or char == " "
        else (f"\\x{ord(char):02x}" if ord(char) < 0x100 else f"\\u{ord(char):04x}" if ord(char) < 0x10000
              else f"\\U{ord(char):08x}")
        for char in str(text)
    )
