"""PointNet attachment classifier, with every ensemble member's weights stacked in one module.

SPEC section 3 (paper Sec. Classifier): for a partial point cloud P and query points Q on the resection
surface S (z = 0), each member f_theta_j outputs logits over {0 not attached, 1 attached, 2 occluded}
for every q in Q.

Architecture of one member (PointNet, Qi et al. 2017, with a per-query head):

* normalisation: c = mean of the query points' (x, y); every point p (cloud and queries) becomes
  ((p_x - c_x) / s, (p_y - c_y) / s, p_z / s) with the fixed length s = ``ModelConfig.scale_m``
  (0.1 m). z is not shifted because the surface is z = 0 in the scene frame. The model therefore
  depends only on the shape of the scene relative to the query grid, not on where the tissue sits.
* global feature: a shared per-point MLP on the normalised cloud, max-pooled over the points
  (symmetric, so the output does not depend on the order of the cloud's points);
* local feature of a query q: its k nearest cloud points in (x, y) (what lies above / around q), as
  offsets o = (p_x - q_x, p_y - q_y, p_z) in units of ``local_scale_m``, through one shared linear
  layer + ReLU, max-pooled over the k neighbours (a one-layer PointNet++ grouping centred at q; it
  carries most of the occlusion signal). Because the layer is linear and ReLU is monotone,
  max_k relu(W o_k + b) = relu(max_k (W p_k) - W q + b): W p is computed once per cloud point rather
  than once per (query, neighbour) pair, which makes the local feature almost free;
* head: MLP on [normalised q, local feature, global feature] -> 3 logits.

All N_e members live in one module: every linear layer holds an (N_e, in, out) weight and is applied
with one batched matrix product, so the ensemble is evaluated in one pass (a grouped layer, not a
Python loop over members) and training the stacked module with a summed loss is exactly N_e
independent trainings (Adam's update is element-wise and the members share no parameter).

Shapes: E = members, B = scenes, n = cloud points, N = query points, k = neighbours.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

N_CLASSES = 3
NOT_ATTACHED, ATTACHED, OCCLUDED = 0, 1, 2


@dataclass(frozen=True)
class ModelConfig:
    """Hyper-parameters of one member (shared by all members of an ensemble).

    Attributes:
        point_channels: widths of the shared per-point MLP (the last is the global feature size).
        local_channels: width of the local feature (one linear layer over the neighbour offsets).
        head_channels: hidden widths of the per-query head.
        k_neighbours: cloud points grouped around each query point (nearest in x, y).
        scale_m: normalisation length s, metres.
        local_scale_m: length unit of the local offsets, metres.
        n_points: clouds larger than this are subsampled to it (deterministically, see
            :func:`bro_console.perception.ensemble.subsample_cloud`); the local features use these points.
        global_points: the global feature is max-pooled over a subsample of this many of them (random
            per step in training, fixed-seed at inference); the per-point MLP dominates the cost.
        workspace_limit: cloud points whose normalised |x|, |y| or z exceed this are outside the trained
            workspace (3.0 = 30 cm from the query grid's centre at s = 0.1 m).
    """

    point_channels: tuple[int, ...] = (32, 64, 128)
    local_channels: int = 32
    head_channels: tuple[int, ...] = (128, 64)
    k_neighbours: int = 16
    scale_m: float = 0.1
    local_scale_m: float = 0.02
    n_points: int = 2048
    global_points: int = 2048
    workspace_limit: float = 3.0

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        fields: dict = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**fields)


class EnsembleLinear(nn.Module):
    """N_e independent linear maps applied in one batched product: y_e = x_e W_e + b_e.

    Args:
        n_members: N_e.
        in_features, out_features: sizes of one member's map.
        seeds: one seed per member for its initialisation (torch's ``nn.Linear`` default,
            U(-1/sqrt(in), 1/sqrt(in)) for weight and bias).
        bias: whether to add b_e.
    """

    def __init__(self, n_members: int, in_features: int, out_features: int, seeds: list[int], bias: bool = True):
        super().__init__()
        bound = 1.0 / math.sqrt(in_features)
        weight = torch.empty(n_members, in_features, out_features)
        b = torch.empty(n_members, 1, out_features)
        for e, seed in enumerate(seeds):
            g = torch.Generator().manual_seed(int(seed))
            weight[e].uniform_(-bound, bound, generator=g)
            b[e].uniform_(-bound, bound, generator=g)
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(b) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (E, ..., in) -> (E, ..., out)."""
        shape = x.shape
        flat = x.reshape(shape[0], -1, shape[-1])
        if self.bias is None:
            out = torch.bmm(flat, self.weight)
        else:
            out = torch.baddbmm(self.bias, flat, self.weight)
        return out.reshape(*shape[:-1], out.shape[-1])


def _mlp(n_members: int, widths: list[int], seeds: list[int], tag: int) -> nn.ModuleList:
    layers = nn.ModuleList()
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        layers.append(EnsembleLinear(n_members, a, b, [s * 1000 + tag * 100 + i for s in seeds]))
    return layers


def _run_mlp(layers: nn.ModuleList, x: torch.Tensor, last_relu: bool = True) -> torch.Tensor:
    for i, layer in enumerate(layers):
        x = layer(x)
        if last_relu or i < len(layers) - 1:
            x = torch.relu_(x)  # in place: baddbmm does not keep its output for backward
    return x


def normalise(
    cloud: torch.Tensor, queries: torch.Tensor, scale_m: float, centre: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Centre on the query grid's (x, y) mean and divide by ``scale_m`` (z is not shifted).

    Args:
        cloud: (..., n, 3) metres, scene frame.
        queries: (..., N, 3) metres, scene frame.
        centre: (..., 1, 2) grid centre, metres; default: the mean of ``queries``' (x, y) (training passes
            the full grid's centre when it feeds a subset of the grid).

    Returns:
        (cloud, queries) in normalised units, same shapes.
    """
    if centre is None:
        centre = queries[..., :2].mean(dim=-2, keepdim=True)
    shift = torch.cat([centre, torch.zeros_like(centre[..., :1])], dim=-1)
    return (cloud - shift) / scale_m, (queries - shift) / scale_m


def knn_xy(cloud: torch.Tensor, queries: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of each query's k nearest cloud points in (x, y) (a k-d tree per scene, on the CPU).

    Args:
        cloud: (B, n, 3); queries: (B, N, 3); k: clipped to n.

    Returns:
        (B, N, min(k, n)) int64 indices into the cloud, on the cloud's device.
    """
    k = min(k, cloud.shape[-2])
    c = cloud[..., :2].detach().cpu().numpy()
    q = queries[..., :2].detach().cpu().numpy()
    idx = np.stack([cKDTree(c[b]).query(q[b], k=k)[1].reshape(q.shape[1], k) for b in range(c.shape[0])])
    return torch.from_numpy(idx.astype(np.int64)).to(cloud.device)


def _running_max(rows: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """max_j rows[idx[:, j]] for rows (n, C), idx (N, k), in place over j (no autograd)."""
    out = rows.index_select(0, idx[:, 0])
    for j in range(1, idx.shape[1]):
        torch.maximum(out, rows.index_select(0, idx[:, j]), out=out)
    return out


def _max_gather(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """out[e, b, i] = max_j values[e, b, idx[., i, j]].

    Args:
        values: (E, B, n, C); idx: (B, N, k) shared by every member, or (E*B, N, k).

    Returns:
        (E, B, N, C).
    """
    e, b, n, c = values.shape
    if idx.shape[0] == b:  # shared neighbours: gather rows holding every member's channels at once
        rows = values.permute(1, 2, 0, 3).reshape(b, n, e * c)
        if torch.is_grad_enabled():
            picked = rows[torch.arange(b, device=idx.device).reshape(b, 1, 1), idx]  # (B, N, k, E*C)
            out = picked.amax(dim=2)
        else:  # inference: a running maximum over neighbours, 2x faster than materialising all k
            out = torch.stack([_running_max(rows[i], idx[i]) for i in range(b)])
        return out.reshape(b, -1, e, c).permute(2, 0, 1, 3)
    base = torch.arange(e * b, device=idx.device).reshape(-1, 1, 1) * n
    picked = values.reshape(-1, c)[idx + base]  # (E*B, N, k, C)
    return picked.amax(dim=2).reshape(e, b, -1, c)


class AttachmentNet(nn.Module):
    """N_e stacked PointNet attachment classifiers (see the module docstring).

    Args:
        config: architecture and normalisation.
        seeds: one initialisation seed per member; ``len(seeds)`` is N_e.
    """

    def __init__(self, config: ModelConfig, seeds: list[int]):
        super().__init__()
        if len(seeds) == 0:
            raise ValueError("seeds must name at least one member")
        self.config = config
        self.seeds = [int(s) for s in seeds]
        e = len(seeds)
        c = config
        self.point_mlp = _mlp(e, [3, *c.point_channels], self.seeds, 1)
        self.local = EnsembleLinear(e, 3, c.local_channels, [s * 1000 + 201 for s in self.seeds])
        h1 = c.head_channels[0]
        self.head_query = EnsembleLinear(e, 3 + c.local_channels, h1, [s * 1000 + 301 for s in self.seeds])
        # The global feature enters the first head layer as a per-scene bias W_g g, computed once per
        # scene rather than once per query point.
        self.head_global = EnsembleLinear(e, c.point_channels[-1], h1, [s * 1000 + 302 for s in self.seeds], bias=False)
        self.head_mlp = _mlp(e, [*c.head_channels, 3], self.seeds, 4)

    @property
    def n_members(self) -> int:
        return len(self.seeds)

    def forward(
        self,
        cloud: torch.Tensor,
        queries: torch.Tensor,
        shared: bool = False,
        centre: torch.Tensor | None = None,
        global_cloud: torch.Tensor | None = None,
        neighbours: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Logits for every member, scene and query point.

        Args:
            cloud: (E, B, n, 3) metres, scene frame; with ``shared=True`` (B, n, 3), the same for every
                member (neighbours found once, then all members evaluated together).
            queries: (E, B, N, 3) or, with ``shared=True``, (B, N, 3); metres, scene frame, on z = 0.
            shared: whether all members see the same input.
            centre: (..., 1, 2) the query grid's centre per scene (see :func:`normalise`); default: the
                mean of ``queries``.
            global_cloud: the points (a subset of ``cloud``, same leading shape, any count) the global
                feature pools over; default ``cloud``.
            neighbours: (B or E*B, N, k) indices into ``cloud`` of each query's nearest points in (x, y)
                (:func:`knn_xy`); default: computed here. Training precomputes them once per scene.

        Returns:
            (E, B, N, 3) logits.
        """
        c = self.config
        e = self.n_members
        if centre is None:
            centre = queries[..., :2].mean(dim=-2, keepdim=True)
        global_cloud, _ = normalise(cloud if global_cloud is None else global_cloud, queries, c.scale_m, centre)
        cloud, queries = normalise(cloud, queries, c.scale_m, centre)
        idx = neighbours
        if idx is None:
            idx = knn_xy(cloud.reshape(-1, *cloud.shape[-2:]), queries.reshape(-1, *queries.shape[-2:]), c.k_neighbours)
        if shared:
            cloud = cloud.unsqueeze(0).expand(e, *cloud.shape)
            queries = queries.unsqueeze(0).expand(e, *queries.shape)
            global_cloud = global_cloud.unsqueeze(0).expand(e, *global_cloud.shape)
        r = c.scale_m / c.local_scale_m
        w, b = self.local.weight, self.local.bias
        assert b is not None  # the local layer is built with a bias
        surface_q = torch.cat([queries[..., :2], torch.zeros_like(queries[..., 2:])], dim=-1)
        point_term = torch.bmm((r * cloud).reshape(e, -1, 3), w).reshape(*cloud.shape[:-1], -1)
        query_term = torch.baddbmm(-b, (r * surface_q).reshape(e, -1, 3), w).reshape(*queries.shape[:-1], -1)
        local = torch.relu_(_max_gather(point_term, idx) - query_term)  # (E, B, N, C_l)
        g = _run_mlp(self.point_mlp, global_cloud).amax(dim=-2)  # (E, B, C)
        h = self.head_query(torch.cat([queries, local], dim=-1))
        h = torch.relu_(h + self.head_global(g).unsqueeze(-2))
        return _run_mlp(self.head_mlp, h, last_relu=False)

    def subset(self, members: list[int]) -> "AttachmentNet":
        """A new module holding copies of the chosen members' weights (in the given order)."""
        if not members or any(not 0 <= m < self.n_members for m in members):
            raise ValueError(f"members must be a non-empty list of indices in [0, {self.n_members}), got {members}")
        out = AttachmentNet(self.config, [self.seeds[m] for m in members])
        index = torch.as_tensor(members)
        out.load_state_dict({k: v.detach()[index].clone() for k, v in self.state_dict().items()})
        return out
