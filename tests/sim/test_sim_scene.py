"""Scene configuration loading and scene sampling (issue 3: presets, strict TOML, determinism)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bro_console.sim.config import PRIMITIVES, SceneConfig, load_scene_config
from bro_console.sim.scene import Scene


@pytest.mark.parametrize("name", PRIMITIVES)
def test_presets_load_with_table_one_values(name: str) -> None:
    config = load_scene_config(name)
    assert config.name == name and config.tissue.primitive == name
    expected = {"box": (1000.0, 10, 15), "cylinder": (1000.0, 8, 15), "ellipsoid": (5000.0, 3, 45)}[name]
    assert (config.tissue.youngs_modulus_mean_pa, config.discs.count_max, config.discs.points_per_disc) == expected
    assert config.tissue.length_range_m == (0.075, 0.15) and config.tissue.thickness_range_m == (0.01, 0.015)


def test_load_by_path(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text('[tissue]\nprimitive = "cylinder"\n[discs]\ncount_max = 2\n')
    config = load_scene_config(path)
    assert config.name == "mine" and config.tissue.primitive == "cylinder" and config.discs.count_max == 2


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[camera]\nwidht = 320\n", "camera.widht"),
        ("[camera]\nwidth = 0\n", "camera.width"),
        ("[camera]\nwidth = 320.5\n", "camera.width"),
        ("[tissue]\npoisson_ratio = 0.5\n", "tissue.poisson_ratio"),
        ('[tissue]\nprimitive = "sphere"\n', "tissue.primitive"),
        ("[tissue]\nlength_range_m = [0.1]\n", "tissue.length_range_m"),
        ("[tissue]\nlength_range_m = [0.2, 0.1]\n", "tissue.length_range_m"),
        ("[discs]\ncount_min = 5\ncount_max = 2\n", "discs.count_min"),
        ("[query]\nspacing_m = true\n", "query.spacing_m"),
        ("[lighting]\nx = 1\n", "lighting"),
    ],
)
def test_bad_scene_file_names_the_key(tmp_path: Path, text: str, key: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        load_scene_config(path)


def test_unknown_scene_name_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown scene 'sphere'"):
        load_scene_config("sphere")
    with pytest.raises(ValueError, match="no such scene file"):
        load_scene_config(tmp_path / "absent.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[tissue\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_scene_config(broken)


@pytest.mark.parametrize("name", PRIMITIVES)
def test_same_seed_gives_identical_scene(name: str) -> None:
    config = load_scene_config(name)
    a, b, c = Scene.sample(config, 11), Scene.sample(config, 11), Scene.sample(config, 12)
    assert np.array_equal(a.mesh.nodes, b.mesh.nodes) and np.array_equal(a.mesh.tets, b.mesh.tets)
    assert np.array_equal(a.query_points, b.query_points)
    assert len(a.discs) == len(b.discs)
    for da, db in zip(a.discs, b.discs):
        assert np.array_equal(da.centre, db.centre) and np.array_equal(da.node_indices, db.node_indices)
        assert np.array_equal(da.point_indices, db.point_indices) and da.radius_m == db.radius_m
    assert (a.youngs_modulus_pa, a.length_m) != (c.youngs_modulus_pa, c.length_m)


@pytest.mark.parametrize("name", PRIMITIVES)
def test_sampled_dimensions_and_discs_follow_the_config(name: str) -> None:
    config = load_scene_config(name)
    counts = set()
    for seed in range(40):
        scene = Scene.sample(config, seed)
        t = config.tissue
        assert t.length_range_m[0] <= scene.length_m <= t.length_range_m[1]
        assert t.thickness_range_m[0] <= scene.thickness_m <= t.thickness_range_m[1]
        assert scene.youngs_modulus_pa >= t.youngs_modulus_min_pa
        assert np.isclose(scene.mesh.nodes[:, 2].max(), scene.thickness_m)
        assert config.discs.count_min <= len(scene.discs) <= config.discs.count_max
        counts.add(len(scene.discs))
        bottom = set(scene.mesh.bottom_nodes().tolist())
        for disc in scene.discs:
            assert scene.in_footprint(disc.centre[None])[0]
            assert disc.point_indices.size == config.discs.points_per_disc
            # The disc's points are the k nearest query points and the disc covers them.
            distance = np.linalg.norm(scene.query_points[:, :2] - disc.centre, axis=1)
            kth = np.sort(distance)[config.discs.points_per_disc - 1]
            assert np.all(distance[disc.point_indices] <= kth + 1e-12)
            assert np.isclose(distance[disc.point_indices].max(), disc.radius_m)
            assert disc.node_indices.size >= 1 and set(disc.node_indices.tolist()) <= bottom
    assert len(counts) > 1


def test_query_grid_covers_footprint_with_margin() -> None:
    config = load_scene_config("box")
    scene = Scene.sample(config, 5)
    q = scene.query_points
    spacing, margin = config.query.spacing_m, config.query.margin_m
    assert np.all(q[:, 2] == 0.0)
    assert q[:, 0].max() >= scene.length_m / 2 + margin - spacing
    assert q[:, 1].min() <= -(scene.width_m / 2 + margin - spacing)
    rows, columns = scene.grid_shape
    assert rows * columns == q.shape[0]
    assert np.allclose(np.diff(q[:columns, 0]), spacing)


def test_sample_rejects_bad_seed() -> None:
    with pytest.raises(ValueError, match="seed"):
        Scene.sample(SceneConfig(), -1)
