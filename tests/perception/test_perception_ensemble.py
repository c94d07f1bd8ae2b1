"""AttachmentEnsemble: persistence, input validation, workspace handling, logit noise, shipped weights."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from bro_console.perception.ensemble import SHIPPED_PATH, AttachmentEnsemble, subsample_cloud
from bro_console.perception.model import AttachmentNet, ModelConfig

SMALL = ModelConfig(point_channels=(16, 32), local_channels=8, head_channels=(32, 16), k_neighbours=6)


@pytest.fixture
def ensemble():
    return AttachmentEnsemble(AttachmentNet(SMALL, [3, 4, 5]))


def test_save_and_load_round_trip(tmp_path, ensemble, scene):
    cloud, queries = scene
    path = ensemble.save(tmp_path / "e.pt")
    loaded = AttachmentEnsemble.load(path)
    assert loaded.n_members == 3 and loaded.config == SMALL and loaded.net.seeds == [3, 4, 5]
    np.testing.assert_array_equal(loaded.predict_proba(cloud, queries), ensemble.predict_proba(cloud, queries))


def test_load_rejects_missing_and_foreign_files(tmp_path):
    with pytest.raises(FileNotFoundError):
        AttachmentEnsemble.load(tmp_path / "none.pt")
    import torch

    torch.save({"format": "other"}, tmp_path / "x.pt")
    with pytest.raises(ValueError, match="not a bro-console"):
        AttachmentEnsemble.load(tmp_path / "x.pt")


@pytest.mark.parametrize(
    "cloud, queries, match",
    [
        (np.zeros((0, 3)), np.zeros((4, 3)), "cloud is empty"),
        (np.zeros((5, 2)), np.zeros((4, 3)), r"cloud must have shape \(n, 3\)"),
        (np.zeros((5, 3)), np.zeros((4,)), r"query_points must have shape \(n, 3\)"),
        (np.array([[0, 0, 0], [0, np.nan, 0.01]]), np.zeros((4, 3)), "cloud has 1 non-finite rows"),
        (np.zeros((5, 3)), np.full((4, 3), np.inf), "query_points has 4 non-finite"),
    ],
)
def test_bad_input_raises_a_named_error(ensemble, cloud, queries, match):
    with pytest.raises(ValueError, match=match):
        ensemble.predict_proba(cloud, queries)


def test_points_outside_the_workspace_are_dropped_with_a_warning(ensemble, scene, caplog):
    cloud, queries = scene
    far = np.array([[2.0, 0.0, 0.01], [0.0, 0.0, 5.0]])
    with caplog.at_level(logging.WARNING, logger="bro_console.perception.ensemble"):
        p = ensemble.predict_proba(np.vstack([cloud, far]), queries)
    assert "2 of 302 points lie outside the trained workspace" in caplog.text
    np.testing.assert_allclose(p, ensemble.predict_proba(cloud, queries), atol=1e-6)


def test_a_cloud_entirely_outside_the_workspace_reports_everything_occluded(ensemble, scene, caplog):
    cloud, queries = scene
    with caplog.at_level(logging.WARNING, logger="bro_console.perception.ensemble"):
        p = ensemble.predict_proba(cloud + np.array([5.0, 0.0, 0.0]), queries)
    assert "every query point is reported occluded" in caplog.text
    assert p.shape == (3, queries.shape[0], 3)
    np.testing.assert_allclose(p[..., 2], 1.0)


def test_logit_noise_is_seeded_and_has_the_requested_spread(scene):
    cloud, queries = scene
    net = AttachmentNet(SMALL, [0])
    clean = AttachmentEnsemble(net).predict_logits(cloud, queries)
    a = AttachmentEnsemble(net, logit_noise_std=2.0, noise_seed=7)
    b = AttachmentEnsemble(net, logit_noise_std=2.0, noise_seed=7)
    first = a.predict_logits(cloud, queries)
    np.testing.assert_array_equal(first, b.predict_logits(cloud, queries))
    assert abs((first - clean).std() - 2.0) < 0.15
    assert not np.array_equal(a.predict_logits(cloud, queries), first)  # fresh noise on every call
    with pytest.raises(ValueError, match="logit_noise_std"):
        AttachmentEnsemble(net, logit_noise_std=-1.0)


def test_member_is_a_one_member_ensemble(ensemble, scene):
    cloud, queries = scene
    one = ensemble.member(1)
    assert one.n_members == 1
    np.testing.assert_allclose(one.predict_proba(cloud, queries)[0], ensemble.predict_proba(cloud, queries)[1], atol=1e-6)


def test_subsample_keeps_small_clouds_and_picks_a_subset_of_large_ones():
    cloud = np.random.default_rng(0).random((50, 3))
    assert subsample_cloud(cloud, 50) is cloud
    sub = subsample_cloud(cloud, 20)
    assert sub.shape == (20, 3) and {tuple(r) for r in sub} <= {tuple(r) for r in cloud}


@pytest.mark.skipif(not SHIPPED_PATH.is_file(), reason=f"no shipped weights at {SHIPPED_PATH} yet")
@pytest.mark.parametrize("primitive", ["box", "cylinder", "ellipsoid"])
def test_shipped_weights_predict_on_a_fresh_simulated_cloud(primitive):
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.errors import SimulationError
    from bro_console.sim.examples import make_training_example

    ensemble = AttachmentEnsemble.load()
    for seed in range(987_654_321, 987_654_324):  # a scene no datagen run of seed 0 produced
        try:
            example = make_training_example(load_scene_config(primitive), seed)
            break
        except SimulationError:
            continue
    p = ensemble.predict_proba(example.cloud, example.query_points)
    assert p.shape == (ensemble.n_members, example.query_points.shape[0], 3)
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-9)
    # balanced accuracy of the ensemble-mean argmax over the classes present; chance is 1/3
    # (measured 0.69-0.87 on these scenes)
    pred, y = p.mean(0).argmax(-1), example.labels
    balanced = np.mean([(pred[y == c] == c).mean() for c in range(3) if (y == c).any()])
    assert balanced > 0.5, balanced
