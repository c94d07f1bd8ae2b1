"""Every size a ROS 1 bag or an MCAP file declares, checked against the file before ``rosbags`` reads it.

``rosbags`` reads a record by asking the file for the length its header declares, so a bag from elsewhere
with one forged length makes it allocate that many bytes (4 GiB from a 32-bit field, more from MCAP's 64-bit
ones). :func:`check_declared_sizes` walks the top-level records first, with seeks only, and refuses a file in
which a record runs past the end or a chunk claims to inflate more than its compression can (issue 24).

ROS 1 (format 2.0): ``#ROSBAG V2.0\\n``, then records of (uint32 header length, header, uint32 data length,
data). MCAP: 8 magic bytes, then records of (uint8 opcode, uint64 length, content), the footer, the magic
again; a Chunk record (opcode 0x06) holds ``uncompressed_size`` at content offset 16 and its
``compressed_size`` after the compression name. ROS 2 bag folders are SQLite (bounded by SQLite) or MCAP.
Inside a chunk, a bz2 or lz4 stream is inflated by ``rosbags`` itself without a limit: not checked here.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

from bro_console.camera.recorded import RecordingError

ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"
_MCAP_CHUNK = 0x06
_MAX_INFLATION = 1100
"""No compressor a bag may use (lz4, zstd) inflates a chunk by more than about 1032:1 (zstd's bound)."""


def _read_exact(file: BinaryIO, size: int, path: Path) -> bytes:
    data = file.read(size)
    if len(data) != size:
        raise RecordingError(f"{path} is not a readable bag: truncated at byte {file.tell()}")
    return data


def _check_ros1(file: BinaryIO, size: int, path: Path) -> None:
    position = len(ROS1_MAGIC)
    while position < size:
        file.seek(position)
        (header_length,) = struct.unpack("<I", _read_exact(file, 4, path))
        if position + 8 + header_length > size:
            raise RecordingError(f"{path} is not a readable bag: the record at byte {position} declares a {header_length}-byte header "
                                 f"past the end of the file ({size} bytes)")
        file.seek(header_length, 1)
        (data_length,) = struct.unpack("<I", _read_exact(file, 4, path))
        end = position + 8 + header_length + data_length
        if end > size:
            raise RecordingError(f"{path} is not a readable bag: the record at byte {position} declares {data_length} bytes of data past "
                                 f"the end of the file ({size} bytes)")
        position = end


def _check_mcap(file: BinaryIO, size: int, path: Path) -> None:
    position = len(MCAP_MAGIC)
    while position < size - len(MCAP_MAGIC):
        file.seek(position)
        opcode, length = struct.unpack("<BQ", _read_exact(file, 9, path))
        if position + 9 + length > size:
            raise RecordingError(f"{path} is not a readable bag: the record at byte {position} declares {length} bytes past the end of "
                                 f"the file ({size} bytes)")
        if opcode == _MCAP_CHUNK:
            if length < 32:
                raise RecordingError(f"{path} is not a readable bag: the chunk at byte {position} is too short ({length} bytes)")
            _, _, uncompressed, _, name_length = struct.unpack("<QQQII", _read_exact(file, 32, path))
            if 32 + name_length + 8 > length:
                raise RecordingError(f"{path} is not a readable bag: the chunk at byte {position} declares a {name_length}-byte name")
            file.seek(name_length, 1)
            (compressed,) = struct.unpack("<Q", _read_exact(file, 8, path))
            if compressed > length or uncompressed > _MAX_INFLATION * compressed + 4096:
                raise RecordingError(f"{path} is not a readable bag: the chunk at byte {position} declares {uncompressed} bytes from "
                                     f"{compressed} in a {length}-byte record")
        position += 9 + length
    file.seek(size - len(MCAP_MAGIC))
    if _read_exact(file, len(MCAP_MAGIC), path) != MCAP_MAGIC:
        raise RecordingError(f"{path} is not a readable bag: it does not end with the MCAP magic (truncated?)")


def check_declared_sizes(path: Path) -> None:
    """Refuse (RecordingError) a ``.bag`` or ``.mcap`` file, or a ROS 2 bag folder's ``.mcap`` files, whose
    records declare sizes they do not hold (a folder's SQLite files are left to SQLite)."""
    if path.is_dir():
        for member in sorted(path.glob("*.mcap")):
            check_declared_sizes(member)
        return
    with path.open("rb") as file:
        size = path.stat().st_size
        head = file.read(len(ROS1_MAGIC))
        if head.startswith(MCAP_MAGIC):
            _check_mcap(file, size, path)
        elif head == ROS1_MAGIC:
            _check_ros1(file, size, path)
        elif path.suffix in (".bag", ".mcap"):
            raise RecordingError(f"{path} is not a readable bag: it starts with neither the ROS 1 bag nor the MCAP magic")
