"""``sessions export --format mcap``: the file reads back with the ``mcap`` reader (protobuf messages decoded
from the schemas stored in the file, not from bro-console's classes), every channel has a known schema,
counts and log times follow the steps, and the decoded cloud, grids and entities equal the stored arrays."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bro_console.cli import main
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore
from bro_console.store.codec import step_details
from bro_console.store.mcap_export import export_mcap
from store_factory import make_info, make_record

mcap_reader = pytest.importorskip("mcap.reader")
protobuf_decoder = pytest.importorskip("mcap_protobuf.decoder")

TINY_SCENE = str(Path(__file__).parents[1] / "loop" / "tiny_box.toml")
STEP_TOPICS = {
    "/camera/points": "foxglove.PointCloud", "/sbhm/mean": "foxglove.Grid", "/sbhm/std": "foxglove.Grid",
    "/acquisition": "foxglove.Grid", "/plan/proposal": "foxglove.SceneUpdate",
    "/plan/executed": "foxglove.SceneUpdate", "/session/proposals": "bro.StepProposal",
}


class JsonDecoderFactory:
    """Decodes ``json`` channels (mcap's DecoderFactory protocol)."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def read_mcap(path: Path) -> list[tuple[str, str, str, int, object]]:
    """(topic, schema name, schema encoding, log time ns, decoded message) in log-time order."""
    with path.open("rb") as stream:
        reader = mcap_reader.make_reader(stream, decoder_factories=[protobuf_decoder.DecoderFactory(),
                                                                    JsonDecoderFactory()])
        return [(channel.topic, schema.name, schema.encoding, message.log_time, decoded)
                for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True)]


def by_topic(messages, topic):
    return [m for m in messages if m[0] == topic]


def cloud_arrays(cloud) -> dict[str, np.ndarray]:
    """Each packed field of a decoded foxglove.PointCloud, read from its declared offset and type."""
    types = {7: "<f4", 8: "<f8", 1: "u1"}  # PackedElementField.NumericType: FLOAT32, FLOAT64, UINT8
    dtype = np.dtype({"names": [f.name for f in cloud.fields], "formats": [types[f.type] for f in cloud.fields],
                      "offsets": [f.offset for f in cloud.fields], "itemsize": cloud.point_stride})
    packed = np.frombuffer(cloud.data, dtype=dtype)
    return {name: packed[name] for name in dtype.names}


def grid_values(grid, query_points: np.ndarray) -> np.ndarray:
    """(N,) the grid's cell values re-ordered to the query points: each cell's centre, from the grid's pose
    and cell size, is matched to the query point there."""
    assert grid.cell_stride == 8 and grid.fields[0].type == 8 and grid.fields[0].offset == 0
    cells = np.frombuffer(grid.data, "<f8")
    rows = len(cells) // grid.column_count
    assert grid.row_stride == 8 * grid.column_count and rows * grid.column_count == len(cells)
    r, c = np.divmod(np.arange(len(cells)), grid.column_count)
    centres = np.stack([grid.pose.position.x + (c + 0.5) * grid.cell_size.x,
                        grid.pose.position.y + (r + 0.5) * grid.cell_size.y], axis=1)
    distance = np.linalg.norm(centres[:, None, :] - query_points[None, :, :2], axis=2)
    nearest = distance.argmin(axis=1)
    assert distance.min(axis=1).max() < 1e-9 and len(np.unique(nearest)) == len(query_points)
    values = np.empty(len(query_points))
    values[nearest] = cells
    return values


def sphere_centres(update, entity_id: str) -> np.ndarray:
    entity = next(e for e in update.entities if e.id == entity_id)
    return np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in entity.spheres])


def synthetic_store(tmp_path, n_steps=3):
    store = SessionStore(tmp_path / "s.db")
    session_id = store.create_session(make_info())
    for index in range(n_steps):
        store.append_step(session_id, make_record(index))
    return store, session_id


def test_synthetic_session_reads_back(tmp_path):
    store, session_id = synthetic_store(tmp_path)
    records = list(store.steps(session_id))
    query_points = store.session(session_id).info.query_points
    result = export_mcap(store, session_id, tmp_path / "s.mcap")
    messages = read_mcap(tmp_path / "s.mcap")

    topics = {topic: (schema, encoding) for topic, schema, encoding, _, _ in messages}
    assert {t: s for t, (s, _) in topics.items()} == {**STEP_TOPICS, "/session/decisions": "bro.OperatorDecision"}
    assert all(encoding == ("jsonschema" if topic.startswith("/session") else "protobuf")
               for topic, (_, encoding) in topics.items())
    assert result.messages == {**{t: 3 for t in STEP_TOPICS}, "/session/decisions": 6}
    assert any("camera" in reason for reason in result.omitted)  # no pose given: no /tf

    for topic in STEP_TOPICS:
        assert [m[3] for m in by_topic(messages, topic)] == [round(r.created_s * 1e9) for r in records]
    assert [m[3] for m in by_topic(messages, "/session/decisions")] == sorted(
        round(d.time_s * 1e9) for r in records for d in r.decisions)

    for record, (_, _, _, _, cloud) in zip(records, by_topic(messages, "/camera/points")):
        fields = cloud_arrays(cloud)
        assert cloud.frame_id == "scene"
        np.testing.assert_array_equal(np.stack([fields["x"], fields["y"], fields["z"]], axis=1), record.cloud)
        np.testing.assert_array_equal(np.stack([fields["red"], fields["green"], fields["blue"]], axis=1),
                                      record.cloud_colors)
    for record, mean, std, acquisition in zip(records, *(by_topic(messages, t) for t in
                                                          ("/sbhm/mean", "/sbhm/std", "/acquisition"))):
        np.testing.assert_array_equal(grid_values(mean[4], query_points), record.mu_f)
        np.testing.assert_allclose(grid_values(std[4], query_points), np.sqrt(np.diag(record.sigma_f)), rtol=1e-12)
        np.testing.assert_array_equal(grid_values(acquisition[4], query_points), record.acquisition_values)

    for record, proposal, executed, log in zip(records, *(by_topic(messages, t) for t in
                                                           ("/plan/proposal", "/plan/executed", "/session/proposals"))):
        q_star = np.append(query_points[record.proposal.acquisition_index], 0.0)
        np.testing.assert_array_equal(sphere_centres(proposal[4], "q_star"), [q_star])
        np.testing.assert_array_equal(sphere_centres(proposal[4], "incision")[:, :2],
                                      query_points[record.proposal.incision_indices])
        plane = next(e for e in proposal[4].entities if e.id == "plane").lines[0]
        a, b, c = record.proposal.plane
        for point in plane.points:  # the drawn line lies on a x + b y = c
            assert abs(a * point.x + b * point.y - c) < 1e-9
        np.testing.assert_array_equal(sphere_centres(executed[4], "executed_q_star")[0, :2],
                                      query_points[record.executed.q_star_index])
        assert len(next(e for e in executed[4].entities if e.id == "executed_incision").spheres) == 2
        assert log[4] == {"step": record.index, "created_s": record.created_s, "acquisition": record.acquisition,
                          **json.loads(json.dumps(step_details(record))), "timings_s": record.timings_s,
                          "metrics": {"auprc": record.metrics.auprc, "discs_left": 3, "incision_accuracy": None,
                                      "incision_accuracy_any_disc": None}}
    decisions = [m[4] for m in by_topic(messages, "/session/decisions")]
    assert sorted((d["step"], d["gate"], d["kind"], d["operator"]) for d in decisions) == sorted(
        (r.index, d.gate, d.kind, d.operator) for r in records for d in r.decisions)


def test_existing_file_is_refused_and_irregular_points_give_no_grid(tmp_path):
    store, session_id = synthetic_store(tmp_path, n_steps=1)
    (tmp_path / "s.mcap").write_bytes(b"keep")
    with pytest.raises(FileExistsError):
        export_mcap(store, session_id, tmp_path / "s.mcap")
    assert (tmp_path / "s.mcap").read_bytes() == b"keep"

    info = make_info()
    points = info.query_points.copy()
    points[3] += 0.001  # one point off the lattice
    irregular = SessionStore(tmp_path / "i.db")
    other = irregular.create_session(type(info)(info.scene, info.settings, info.seed, info.robot_backend, points))
    irregular.append_step(other, make_record(0))
    result = export_mcap(irregular, other, tmp_path / "i.mcap")
    assert not {"/sbhm/mean", "/sbhm/std", "/acquisition"} & set(result.messages)
    assert any("regular grid" in reason for reason in result.omitted)
    assert result.messages["/plan/proposal"] == 1


@pytest.fixture(scope="module")
def simulated_session(tmp_path_factory, untrained_ensemble):
    folder = tmp_path_factory.mktemp("sim")
    store = SessionStore(folder / "s.db")
    settings = LoopSettings(max_steps=2, mc_samples=100, plane_samples=200, seed=5, confirm_empty_incisions=True)
    loop = simulated_loop(TINY_SCENE, 3, settings, store=store, classifier=untrained_ensemble)
    loop.run()
    loop.events.close()
    return store, loop.session_id, folder


def test_simulated_session_through_the_cli(simulated_session, capsys):
    from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM
    from bro_console.robot.psm_model import JOINT_NAMES
    from bro_console.sim.camera import SimCamera
    from bro_console.sim.config import load_scene_config

    store, session_id, folder = simulated_session
    out = folder / "session.mcap"
    assert main(["sessions", "export", str(store.path), str(session_id), "--format", "mcap", "--out", str(out),
                 "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    records = list(store.steps(session_id))
    query_points = store.session(session_id).info.query_points
    messages = read_mcap(out)
    counts = {topic: len(by_topic(messages, topic)) for topic in {m[0] for m in messages}}
    assert counts == printed["messages"] and printed["omitted"] == []
    assert {t: counts[t] for t in (*STEP_TOPICS, "/tf", "/psm/joint_states")} == {
        t: len(records) for t in (*STEP_TOPICS, "/tf", "/psm/joint_states")}
    assert counts.get("/session/decisions", 0) == sum(len(r.decisions) for r in records)

    for record, (_, _, _, time_ns, cloud) in zip(records, by_topic(messages, "/camera/points")):
        fields = cloud_arrays(cloud)
        assert time_ns == round(record.created_s * 1e9)
        np.testing.assert_allclose(np.stack([fields["x"], fields["y"], fields["z"]], axis=1), record.cloud, atol=1e-6)
    for record, mean in zip(records, by_topic(messages, "/sbhm/mean")):
        np.testing.assert_allclose(grid_values(mean[4], query_points), record.mu_f, atol=1e-6)
        assert mean[4].pose.position.z == pytest.approx(query_points[:, 2].mean())

    for record, (_, _, _, _, joints) in zip(records, by_topic(messages, "/psm/joint_states")):
        assert [j.name for j in joints.joints] == [*JOINT_NAMES, "jaw"]
        np.testing.assert_array_equal([j.position for j in joints.joints[:-1]], record.driver_state["joints"])

    # The frame tree is the calibration: /tf's camera transform maps the camera origin and axes like camera_to_scene.
    from scipy.spatial.transform import Rotation

    camera_to_scene = SimCamera.from_config(load_scene_config(TINY_SCENE).camera).camera_to_scene
    tf = by_topic(messages, "/tf")[0][4]
    poses = {}
    for transform in tf.transforms:
        assert transform.parent_frame_id == "scene"
        q = transform.rotation
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        pose[:3, 3] = [transform.translation.x, transform.translation.y, transform.translation.z]
        poses[transform.child_frame_id] = pose
    assert set(poses) == {"camera", "psm_base"}
    np.testing.assert_allclose(poses["camera"], camera_to_scene, atol=1e-9)
    np.testing.assert_allclose(poses["psm_base"], DEFAULT_SCENE_FROM_RCM, atol=1e-9)

    # the default format is still the folder, and the output is given once
    assert main(["sessions", "export", str(store.path), str(session_id), str(folder / "folder")]) == 0
    assert (folder / "folder" / "session.json").is_file()
    capsys.readouterr()
    assert main(["sessions", "export", str(store.path), str(session_id), "--format", "mcap"]) != 0
    assert main(["sessions", "export", str(store.path), str(session_id), "--format", "mcap", "--out",
                 str(out)]) != 0  # exists
    assert "exists" in capsys.readouterr().err
