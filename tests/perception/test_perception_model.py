"""The stacked PointNet: shapes, batched members == per-member loop, symmetry and normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bro_console.perception.ensemble import AttachmentEnsemble
from bro_console.perception.model import AttachmentNet, EnsembleLinear, ModelConfig

SMALL = ModelConfig(point_channels=(16, 32), local_channels=8, head_channels=(32, 16), k_neighbours=6, n_points=512)


def test_shapes_for_shared_and_per_member_inputs():
    net = AttachmentNet(SMALL, [0, 1, 2])
    assert net(torch.rand(2, 50, 3), torch.rand(2, 7, 3), shared=True).shape == (3, 2, 7, 3)
    assert net(torch.rand(3, 2, 50, 3), torch.rand(3, 2, 7, 3)).shape == (3, 2, 7, 3)


def test_members_differ_by_seed_and_same_seed_gives_same_weights():
    a, b = AttachmentNet(SMALL, [0, 1]), AttachmentNet(SMALL, [0, 1])
    for (_, pa), (_, pb) in zip(a.named_parameters(), b.named_parameters()):
        assert torch.equal(pa, pb)
    w = a.point_mlp[0].weight
    assert not torch.allclose(w[0], w[1])


def test_batched_ensemble_equals_per_member_loop(scene):
    cloud, queries = scene
    ens = AttachmentEnsemble(AttachmentNet(ModelConfig(), list(range(20))))
    batched = ens.predict_proba(cloud, queries)
    loop = np.stack([ens.member(j).predict_proba(cloud, queries)[0] for j in range(20)])
    assert batched.shape == (20, queries.shape[0], 3)
    np.testing.assert_allclose(batched.sum(-1), 1.0, atol=1e-12)
    assert np.abs(batched - loop).max() < 1e-6
    # per-member inputs (the training path) agree with the shared path too
    c = torch.as_tensor(cloud, dtype=torch.float32)
    q = torch.as_tensor(queries, dtype=torch.float32)
    with torch.no_grad():
        shared = ens.net(c[None], q[None], shared=True)
        separate = ens.net(c.expand(20, 1, -1, -1), q.expand(20, 1, -1, -1))
    assert (shared - separate).abs().max() < 1e-4


def test_cloud_point_order_does_not_matter(scene):
    cloud, queries = scene
    ens = AttachmentEnsemble(AttachmentNet(SMALL, [0, 1, 2]))
    perm = np.random.default_rng(1).permutation(cloud.shape[0])
    np.testing.assert_allclose(ens.predict_proba(cloud[perm], queries), ens.predict_proba(cloud, queries), atol=1e-6)


def test_order_does_not_matter_when_the_cloud_is_subsampled(scene):
    _, queries = scene
    cloud = np.random.default_rng(2).uniform(-0.03, 0.03, (900, 3))
    ens = AttachmentEnsemble(AttachmentNet(SMALL, [0, 1]))  # n_points = 512 < 900
    perm = np.random.default_rng(3).permutation(900)
    np.testing.assert_allclose(ens.predict_proba(cloud[perm], queries), ens.predict_proba(cloud, queries), atol=1e-6)


def test_output_is_invariant_to_moving_the_scene_in_the_surface_plane(scene):
    cloud, queries = scene
    ens = AttachmentEnsemble(AttachmentNet(SMALL, [0, 1]))
    shift = np.array([0.07, -0.04, 0.0])
    np.testing.assert_allclose(ens.predict_proba(cloud + shift, queries + shift), ens.predict_proba(cloud, queries), atol=1e-5)


def test_output_depends_on_the_cloud(scene):
    cloud, queries = scene
    ens = AttachmentEnsemble(AttachmentNet(SMALL, [0]))
    raised = cloud + np.array([0.0, 0.0, 0.02])
    assert np.abs(ens.predict_proba(raised, queries) - ens.predict_proba(cloud, queries)).max() > 1e-4


def test_subset_copies_the_chosen_members():
    net = AttachmentNet(SMALL, [5, 6, 7])
    sub = net.subset([2, 0])
    assert sub.seeds == [7, 5]
    assert torch.equal(sub.head_query.weight[0], net.head_query.weight[2])
    with pytest.raises(ValueError, match="members"):
        net.subset([3])


def test_ensemble_linear_is_one_linear_map_per_member():
    layer = EnsembleLinear(2, 3, 4, [0, 1])
    x = torch.rand(2, 5, 3)
    y = layer(x)
    for e in range(2):
        torch.testing.assert_close(y[e], x[e] @ layer.weight[e] + layer.bias[e])
