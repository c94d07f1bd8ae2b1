"""Recordings and camera calibrations from elsewhere cannot hurt the tool (issue 24, section 4): a recording
folder never follows a symlink or reads a file outside itself, camera.json and calibrations have size and
depth limits, images and arrays are size-checked on their headers before decoding; each refusal is a
RecordingError / ValueError of one line (exit code 2 from ``run``/``serve``). Fuzz tests mutate a valid
recording folder, camera.json, a calibration, a ROS 1 bag and a ROS 2 MCAP file."""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from fuzzing import byte_mutations, fuzz, json_mutation
from PIL import Image

from bro_console.camera.calibration import load_camera_to_scene
from bro_console.camera.frames import CameraIntrinsics, RGBDFrame, look_at
from bro_console.camera.recorded import RecordedFrames, RecordingError
from bro_console.cli import main

W, H = 16, 12
TRANSFORM = look_at(np.array([0.0, 0.0, 0.3]), np.zeros(3), up=np.array([0.0, 1.0, 0.0]))
CAMERA_JSON = {"intrinsics": {"width": W, "height": H, "fx": 16.0, "fy": 16.0, "cx": 7.5, "cy": 5.5},
               "camera_to_scene": TRANSFORM.tolist(), "depth_scale_m": 0.001}


def recording(folder: Path) -> Path:
    """A valid recording: camera.json, depth 0 and 2 as 16-bit PNG, depth 1 as .npy, colour PNGs."""
    folder.mkdir()
    (folder / "camera.json").write_text(json.dumps(CAMERA_JSON))
    depth_mm = np.full((H, W), 300, np.uint16)
    Image.fromarray(depth_mm).save(folder / "depth_0000.png")
    np.save(folder / "depth_0001.npy", np.full((H, W), 0.29))
    Image.fromarray(depth_mm + 5).save(folder / "depth_0002.png")
    for number in range(3):
        Image.fromarray(np.full((H, W, 3), 40 * number, np.uint8)).save(folder / f"color_{number:04d}.png")
    return folder


def read_all(folder: Path) -> None:
    frames = RecordedFrames(folder)
    for frame in frames:
        assert frame.depth_m.shape == (frames.intrinsics.height, frames.intrinsics.width)


def png_declaring(width: int, height: int) -> bytes:
    """A tiny PNG file whose header (IHDR, with a correct CRC) declares ``width`` x ``height`` pixels."""
    buffer = io.BytesIO()
    Image.new("I;16", (1, 1)).save(buffer, "PNG")
    data = bytearray(buffer.getvalue())
    ihdr = data.index(b"IHDR")
    data[ihdr + 4: ihdr + 12] = struct.pack(">II", width, height)
    data[ihdr + 17: ihdr + 21] = struct.pack(">I", zlib.crc32(bytes(data[ihdr: ihdr + 17])))
    return bytes(data)


def test_a_symlink_to_a_file_elsewhere_is_never_followed(tmp_path):
    secret = tmp_path / "secret.npy"
    np.save(secret, np.full((H, W), 0.3))
    folder = recording(tmp_path / "rec")
    (folder / "depth_0001.npy").unlink()
    (folder / "depth_0001.npy").symlink_to(secret)
    with pytest.raises(RecordingError, match="depth_0001.npy is a symbolic link"):
        read_all(folder)
    (folder / "depth_0001.npy").unlink()
    (folder / "camera.json").rename(tmp_path / "camera.json")
    (folder / "camera.json").symlink_to(tmp_path / "camera.json")
    with pytest.raises(RecordingError, match="camera.json is a symbolic link"):
        read_all(folder)


def test_a_fifo_in_a_recording_is_refused_without_blocking(tmp_path):
    folder = recording(tmp_path / "rec")
    (folder / "depth_0001.npy").unlink()
    os.mkfifo(folder / "depth_0001.npy")
    with pytest.raises(RecordingError, match="not a regular file"):
        read_all(folder)


def test_an_image_declaring_60000_squared_pixels_is_refused_before_decoding(tmp_path):
    folder = recording(tmp_path / "rec")
    (folder / "depth_0002.png").write_bytes(png_declaring(60000, 60000))
    with pytest.raises(RecordingError, match="refused before decoding: Image size .3600000000 pixels"):
        read_all(folder)  # PIL refuses it on the header
    (folder / "depth_0002.png").write_bytes(png_declaring(8000, 8000))
    with pytest.raises(RecordingError, match="declares 8000 x 8000 pixels; the limit is 40000000"):
        read_all(folder)
    (folder / "depth_0002.png").write_bytes(png_declaring(W + 1, H))
    with pytest.raises(RecordingError, match="is 17 x 12 pixels; camera.json says 16 x 12"):
        read_all(folder)


def test_an_array_declaring_more_than_its_file_holds_is_refused_before_allocating(tmp_path):
    folder = recording(tmp_path / "rec")
    path = folder / "depth_0001.npy"
    path.write_bytes(path.read_bytes().replace(f"({H}, {W})".encode(), b"(9999,9)"))  # same header length
    with pytest.raises(RecordingError, match="declares .* bytes of data"):
        read_all(folder)


@pytest.mark.parametrize("name", ["camera.json", "camera_to_scene.json"])
def test_deep_or_huge_json_is_one_line_not_a_recursion_error(tmp_path, name):
    folder = recording(tmp_path / "rec")
    path = folder / name
    path.write_text('{"camera_to_scene": ' + "[" * 200000 + "]" * 200000 + "}")

    def read() -> None:
        RecordedFrames(folder) if name == "camera.json" else load_camera_to_scene(path)

    with pytest.raises(ValueError, match="nests JSON 200001 levels deep; the limit is 32"):
        read()
    path.write_text(json.dumps({**CAMERA_JSON, "pad": "x" * (2**20)}))
    with pytest.raises(ValueError, match="the limit is 1048576"):
        read()


def test_run_names_a_deep_recording_in_one_line_and_writes_no_session(tmp_path, capsys):
    folder = recording(tmp_path / "rec")
    (folder / "camera.json").write_text("[" * 100000 + "]" * 100000)
    session = tmp_path / "s.db"
    assert main(["run", "--recorded", str(folder), "--session", str(session)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("bro-console run: --recorded") and "nests JSON" in err
    assert not session.exists()


# ---- fuzz ---------------------------------------------------------------------------------------------

N_CASES = 150
N_BAG_CASES = 60
"""Fewer bag cases: each one builds rosbags' readers and type store (about 0.1 s)."""


def test_fuzz_recording_folders(tmp_path):
    """Mutated recording folders (a file's bytes, camera.json's structure, a symlink, a FIFO, a folder in a
    file's place): read in full or refused with a RecordingError; nothing written; under 32 MB."""
    valid = recording(tmp_path / "valid")
    outside = tmp_path / "outside.npy"
    np.save(outside, np.full((H, W), 0.3))
    rng = np.random.default_rng(24)
    names = sorted(p.name for p in valid.iterdir())

    work = tmp_path / "work"
    work.mkdir()

    def cases():
        for number in range(N_CASES):
            folder = work / f"case{number}"
            folder.mkdir()
            for name in names:
                (folder / name).write_bytes((valid / name).read_bytes())
            name = names[int(rng.integers(len(names)))]
            kind = int(rng.integers(6))
            if name == "camera.json" and kind < 4:
                description, text = json_mutation(CAMERA_JSON, rng)
                (folder / name).write_text(text)
            elif kind < 4:
                description, data = byte_mutations((valid / name).read_bytes(), rng, hot=128)
                (folder / name).write_bytes(data)
            else:
                (folder / name).unlink()
                description = ("symlink outside", "fifo", "folder")[int(rng.integers(3))]
                {"symlink outside": lambda p: p.symlink_to(outside), "fifo": os.mkfifo,
                 "folder": lambda p: p.mkdir()}[description](folder / name)
            yield f"case {number} ({name}: {description})", lambda folder=folder: read_all(folder)
            shutil.rmtree(folder)

    result = fuzz("recording folder", cases(), RecordingError, watched=work, max_peak_bytes=32 * 2**20)
    assert result.cases == N_CASES and result.refused > 40 and result.accepted > 5


def test_fuzz_camera_json_and_calibration_files(tmp_path):
    """Mutated camera.json (structure and bytes) and camera_to_scene calibrations (JSON and .npy): accepted
    or refused with one ValueError line; under 32 MB."""
    folder = recording(tmp_path / "rec")
    calibration_json = tmp_path / "calibration.json"
    calibration_npy = tmp_path / "calibration.npy"
    np.save(calibration_npy, TRANSFORM)
    rng = np.random.default_rng(7)

    def cases():
        for number in range(N_CASES):
            kind = number % 3
            if kind == 0:
                if rng.random() < 0.7:
                    description, text = json_mutation(CAMERA_JSON, rng)
                    (folder / "camera.json").write_text(text)
                else:
                    description, data = byte_mutations(json.dumps(CAMERA_JSON).encode(), rng)
                    (folder / "camera.json").write_bytes(data)
                yield f"camera.json case {number} ({description})", lambda: RecordedFrames(folder)
            elif kind == 1:
                description, text = json_mutation({"camera_to_scene": TRANSFORM.tolist()}, rng)
                calibration_json.write_text(text)
                yield f"calibration JSON case {number} ({description})", lambda: load_camera_to_scene(calibration_json)
            else:
                np.save(calibration_npy, TRANSFORM)
                description, data = byte_mutations(calibration_npy.read_bytes(), rng, hot=128)
                calibration_npy.write_bytes(data)
                yield f"calibration .npy case {number} ({description})", lambda: load_camera_to_scene(calibration_npy)

    result = fuzz("camera.json + camera calibration", cases(), ValueError, watched=folder,
                  max_peak_bytes=32 * 2**20)
    assert result.cases == N_CASES and result.refused > 40 and result.accepted > 5


@pytest.fixture(scope="module")
def small_frames():
    """Two small RGB-D frames (16 x 12), 0.1 s apart."""
    intrinsics = CameraIntrinsics(W, H, 16.0, 16.0, 7.5, 5.5)
    return [RGBDFrame(depth_m=np.full((H, W), 0.3 + 0.01 * i, np.float32), color=np.full((H, W, 3), 9 * i, np.uint8),
                      intrinsics=intrinsics, camera_to_scene=TRANSFORM, timestamp_s=1000.0 + 0.1 * i)
            for i in range(2)]


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_fuzz_bags(tmp_path, small_frames, kind):
    """Mutated ROS 1 bags and ROS 2 MCAP files: read or refused with a RecordingError; under 64 MB."""
    pytest.importorskip("rosbags")
    from bag_factory import write_bag

    from bro_console.camera.bag_frames import BagFrames

    valid = write_bag(tmp_path / ("valid.bag" if kind == "ros1" else "valid"), small_frames, kind)
    assert len(BagFrames(valid, TRANSFORM)) == 2
    work = tmp_path / "work"
    work.mkdir()
    target = work / ("case.bag" if kind == "ros1" else "case.mcap")
    rng = np.random.default_rng(11)
    data = valid.read_bytes()

    def cases():
        for number in range(N_BAG_CASES):
            description, mutated = byte_mutations(data, rng, hot=1024)
            target.write_bytes(mutated)
            yield f"{kind} case {number} ({description})", lambda: BagFrames(target, TRANSFORM)

    result = fuzz(f"{kind} bag", cases(), RecordingError, watched=work, max_peak_bytes=64 * 2**20)
    assert result.cases == N_BAG_CASES and result.refused > 10
