"""``run --recorded`` on bags: simulated RealSense frames written as a ROS 2 bag and a ROS 1 bag (rosbags'
writers) drive the loop to the same step records as the same frames given as a folder; the PSM's CRTK
state in a bag is recorded in time order; a bad bag is one clear error and writes nothing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bro_console.cli import main
from bro_console.store import SessionStore
from bro_console.store.codec import state_arrays, step_arrays, step_row

pytest.importorskip("rosbags")
from bag_factory import frames_with_table, write_bag, write_folder  # noqa: E402

TINY_SCENE = str(Path(__file__).parents[1] / "loop" / "tiny_box.toml")
UNTIMED = ("created_s", "timings", "decisions", "arrays", "sbhm")
"""Step-row columns that hold wall-clock times (or the blobs compared array by array instead)."""


@pytest.fixture(scope="module")
def recording(tmp_path_factory, untrained_ensemble):
    """Two frames of the tiny scene with a table in view, the camera calibration and the weights file."""
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection

    folder = tmp_path_factory.mktemp("recording")
    frames = frames_with_table(SimulatedDissection.sample(load_scene_config(TINY_SCENE), 3), 2)
    (folder / "camera_to_scene.json").write_text(json.dumps(frames[0].camera_to_scene.tolist()))
    untrained_ensemble.save(folder / "weights.pt")
    return folder, frames


def _run(folder: Path, source: Path, session: Path, *extra: str) -> int:
    bag = [] if source.is_dir() and (source / "camera.json").is_file() else [
        "--camera-calibration", str(folder / "camera_to_scene.json")]
    return main(["run", "--recorded", str(source), *bag, "--steps", "5", "--seed", "1", "--weights",
                 str(folder / "weights.pt"), "--session", str(session), "--json", *extra])


def _steps(session: Path) -> tuple[object, list]:
    store = SessionStore(session, create=False)
    (stored,) = store.sessions()
    return stored, list(store.steps(stored.id))


def _comparable(record) -> tuple[dict, dict]:
    """(the step row without its wall-clock times, every array of the record)."""
    row = {k: v for k, v in step_row(record).items() if k not in UNTIMED}
    row["decisions"] = [{k: v for k, v in d.to_json().items() if k not in ("time_s", "sent_s")}
                       for d in record.decisions]
    return row, {**step_arrays(record), **{f"sbhm.{k}": v for k, v in state_arrays(record.sbhm_state).items()}}


def test_ros2_and_ros1_bags_drive_run_to_the_folder_form_records(tmp_path, recording, capsys):
    folder, frames = recording
    sources = {"folder": write_folder(tmp_path / "frames", frames),
               "ros2": write_bag(tmp_path / "ros2", frames, "ros2"),
               "ros1": write_bag(tmp_path / "r.bag", frames, "ros1")}
    results = {}
    for name, source in sources.items():
        assert _run(folder, source, tmp_path / f"{name}.db") == 0, capsys.readouterr().err
        summary = json.loads(capsys.readouterr().out.splitlines()[-1])
        assert summary["steps"] == 2 and summary["reason"] == "end of the recording"
        results[name] = _steps(tmp_path / f"{name}.db")
    reference_session, reference = results["folder"]
    assert len(reference) == 2 and reference[0].driver_state["driver"] == "RecordedDriver"
    assert not np.array_equal(reference[0].cloud, reference[1].cloud)  # one frame per step, in order
    for name in ("ros2", "ros1"):
        session, records = results[name]
        np.testing.assert_array_equal(session.info.query_points, reference_session.info.query_points)
        assert session.info.settings["recording"]["kind"] == "bag"
        assert session.info.settings["recording"]["stamps_s"] == pytest.approx([1000.0, 1000.1], abs=1e-9)
        assert session.info.settings["recording"]["psm"] is None
        assert len(records) == len(reference)
        for got, want in zip(records, reference):
            got_row, got_arrays = _comparable(got)
            want_row, want_arrays = _comparable(want)
            assert got_row == want_row, name
            assert got_arrays.keys() == want_arrays.keys()
            for key, value in want_arrays.items():
                np.testing.assert_array_equal(got_arrays[key], value, err_msg=f"{name} step {got.index}: {key}")


def test_psm_topics_in_a_bag_are_recorded_in_time_order(tmp_path, recording, capsys):
    folder, frames = recording
    pose = np.eye(4)
    pose[:3, 3] = [0.01, -0.02, 0.15]
    states = [(999.95, [0.1] * 6, 0.3, pose), (1000.05, [0.2] * 6, 0.4, pose), (1000.2, [0.9] * 6, 0.5, pose)]
    bag = write_bag(tmp_path / "psm", frames, "mcap", psm=states)
    assert _run(folder, bag, tmp_path / "s.db") == 0, capsys.readouterr().err
    session, records = _steps(tmp_path / "s.db")
    # Each step's joints are the last measured_js at or before its frame (1000.0 s, then 1000.1 s).
    assert [r.driver_state["joints"] for r in records] == [pytest.approx([0.1] * 6), pytest.approx([0.2] * 6)]
    assert [r.driver_state["jaw_rad"] for r in records] == pytest.approx([0.3, 0.4])
    psm = session.info.settings["recording"]["psm"]
    assert [p["stamps_s"]["cp"] for p in psm] == pytest.approx([999.95, 1000.05])
    np.testing.assert_allclose(psm[1]["tool_pose"], pose, atol=1e-12)
    assert psm[0]["joint_names"] == [f"joint_{i}" for i in range(6)]

    # The session opens in Foxglove with the recorded joints and the camera's calibration on /tf.
    from mcap.reader import make_reader

    assert main(["sessions", "export", str(tmp_path / "s.db"), "last", "--format", "mcap", "--out",
                 str(tmp_path / "s.mcap")]) == 0
    with (tmp_path / "s.mcap").open("rb") as stream:
        counts = make_reader(stream).get_summary().statistics.channel_message_counts
        channels = {c.id: c.topic for c in make_reader(stream).get_summary().channels.values()}
    assert {channels[i]: n for i, n in counts.items() if channels[i] in ("/psm/joint_states", "/tf")} == {
        "/psm/joint_states": 2, "/tf": 2}


def test_without_psm_topics_the_steps_say_so(tmp_path, recording, capsys):
    folder, frames = recording
    assert _run(folder, write_folder(tmp_path / "f", frames[:1]), tmp_path / "s.db") == 0, capsys.readouterr().err
    _, (record,) = _steps(tmp_path / "s.db")
    assert "joints" not in record.driver_state and "measured_js" in record.driver_state["joint_state_error"]


@pytest.mark.parametrize("bad, message", [
    ("no-camera", "has no topic /camera/color/image_raw"),
    ("no-depth", "has no topic /camera/aligned_depth_to_color/image_raw"),
    ("mono8", "depth encoding 'mono8' is not one of"),
    ("truncated-ros1", "is not a readable bag"),
    ("truncated-mcap", "is not a readable bag"),
    ("no-calibration", "a bag needs --camera-calibration"),
])
def test_a_bad_bag_is_one_clear_error_and_writes_nothing(tmp_path, recording, capsys, bad, message):
    from bro_console.camera.bag_frames import REALSENSE_CAMERA_TOPIC, REALSENSE_DEPTH_TOPIC

    folder, frames = recording
    if bad.startswith("truncated"):
        whole = write_bag(tmp_path / ("w.bag" if bad.endswith("ros1") else "w"), frames,
                          "ros1" if bad.endswith("ros1") else "mcap")
        source = tmp_path / f"t{whole.suffix}"
        source.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    else:
        skip = {"no-camera": (REALSENSE_CAMERA_TOPIC,), "no-depth": (REALSENSE_DEPTH_TOPIC,)}.get(bad, ())
        source = write_bag(tmp_path / "b", frames, depth_encoding="mono8" if bad == "mono8" else "16UC1", skip=skip)
    argv = ["run", "--recorded", str(source), "--weights", str(folder / "weights.pt"),
            "--session", str(tmp_path / "s.db")]
    if bad != "no-calibration":
        argv += ["--camera-calibration", str(folder / "camera_to_scene.json")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("bro-console run: --recorded ") and message in err, err
    assert not (tmp_path / "s.db").exists()


def test_options_that_do_not_fit_the_recording_are_refused(tmp_path, recording, capsys):
    folder, frames = recording
    frames_dir = write_folder(tmp_path / "f", frames[:1])
    calibration = str(folder / "camera_to_scene.json")
    for argv, flag in (
        (["--recorded", str(frames_dir), "--camera-calibration", calibration], "--camera-calibration"),
        (["--recorded", str(frames_dir), "--arm", "PSM2"], "--arm PSM2"),
        (["--recorded", str(frames_dir), "--scene", "cylinder"], "--scene cylinder"),
        (["--depth-topic", "/d"], "--depth-topic /d"),
    ):
        assert main(["run", *argv, "--session", str(tmp_path / "s.db")]) == 2
        assert flag in capsys.readouterr().err
        assert not (tmp_path / "s.db").exists()
