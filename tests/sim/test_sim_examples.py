"""Training examples (make_training_example) and the ``bro-console sim`` command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bro_console.cli import main
from bro_console.sim.config import PRIMITIVES, load_scene_config
from bro_console.sim.errors import SimulationError
from bro_console.sim.examples import fixed_size_cloud, make_training_example
from bro_console.sim.scene import Scene


@pytest.mark.parametrize("name", PRIMITIVES)
def test_same_seed_gives_a_bit_identical_example(name: str) -> None:
    config = load_scene_config(name)
    a, b = make_training_example(config, 5), make_training_example(config, 5)
    for field in ("cloud", "query_points", "labels", "truth"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert (a.plane, a.q_star_index, a.cloud_points_raw) == (b.plane, b.q_star_index, b.cloud_points_raw)
    c = make_training_example(config, 6)
    assert a.plane != c.plane


def test_example_shapes_labels_and_scene_match() -> None:
    config = load_scene_config("box")
    example = make_training_example(config, 2, n_points=1024)
    scene = Scene.sample(config, 2)
    n = scene.query_points.shape[0]
    assert example.primitive == "box" and example.seed == 2
    assert example.cloud.shape == (1024, 3) and example.cloud.dtype == np.float32
    assert np.array_equal(example.query_points, scene.query_points)
    assert example.labels.shape == (n,) and set(np.unique(example.labels)) <= {0, 1, 2}
    assert example.truth.shape == (n,) and set(np.unique(example.truth)) <= {0, 1}
    assert np.all(example.truth[example.labels == 1] == 1)
    assert example.inverted_elements == 0
    # q* is under the tissue and lifted by the plane.
    a, b, c = example.plane
    q = scene.query_points[example.q_star_index]
    assert scene.in_footprint(q[None])[0] and a * q[0] + b * q[1] - c >= 0.005 - 1e-12
    with pytest.raises(ValueError, match="n_points"):
        make_training_example(config, 2, n_points=0)


def test_fixed_size_cloud_subsamples_and_pads() -> None:
    rng = np.random.default_rng(0)
    points = np.arange(30, dtype=np.float64).reshape(10, 3)
    small = fixed_size_cloud(points, 4, rng)
    assert small.shape == (4, 3) and len({tuple(p) for p in small}) == 4
    big = fixed_size_cloud(points, 25, rng)
    assert big.shape == (25, 3) and np.array_equal(big[:10], points)
    with pytest.raises(SimulationError, match="empty"):
        fixed_size_cloud(np.zeros((0, 3)), 4, rng)


def test_sim_command_json_and_picture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sim.png"
    assert main(["sim", "--scene", "box", "--seed", "3", "--plane", "0.0,1.0,0.02", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert set(summary) == {
        "scene", "seed", "tets", "discs", "seconds", "inverted_elements", "residual", "max_pin_drift_m",
        "q_star_visible", "cloud_points", "label_counts",
    }
    assert summary["scene"] == "box" and summary["seed"] == 3 and summary["inverted_elements"] == 0
    assert summary["max_pin_drift_m"] <= 1e-4 and summary["cloud_points"] > 1000
    assert sum(summary["label_counts"].values()) == Scene.sample(load_scene_config("box"), 3).query_points.shape[0]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 50_000


def test_sim_command_plans_without_a_plane_and_rejects_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--scene", "cylinder", "--seed", "1", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["scene"] == "cylinder" and isinstance(summary["q_star_visible"], bool)
    assert main(["sim", "--scene", "sphere"]) == 2
    assert "unknown scene 'sphere'" in capsys.readouterr().err
    assert main(["sim", "--plane", "1,2"]) == 2
    assert "--plane" in capsys.readouterr().err
