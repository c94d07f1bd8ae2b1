"""Training the attachment ensemble (paper Sec. Classifier Training, SPEC section 3) and its test metrics.

Recipe (``PRESETS["paper"]``): N_e = 20 members with different seeds, 160 epochs of Adam, learning rate
x0.1 every 80 epochs, cross-entropy with the attached class weighted x6. The paper gives neither the
learning rate nor the batch size; ours are 1e-3 and 32 scenes. ``PRESETS["dev"]`` is the same recipe
scaled to a 2-core developer machine for a few hundred scenes (see its ``note``). ``PRESETS["cpu"]`` keeps
the paper's N_e = 20 and its loss, and scales the schedule so that 20 members over a few thousand scenes
train in about 45 minutes of one CPU core (one torch thread, ~2.5 ms per member, scene and step):

* epochs 12 instead of 160 (x0.075), the learning rate x0.1 once, after 8 (paper: after 80, i.e. at half
  time; we decay at two thirds because a short run is still improving at half time);
* batch 8 scenes instead of 32 (4x the optimiser steps per epoch, which a short run needs more than a
  low-noise gradient);
* 128 random query points per scene and step instead of the whole grid (~900 points, x0.14; a fresh draw
  every step, so over 12 epochs every grid point is seen about 1.7 times per member);
* the global feature max-pooled over 256 random cloud points per step instead of all 2048 (inference
  uses a fixed-seed 256-point subset, so training and use see the same density).

Adam, the x6 attached class weight, the architecture and the split are the paper preset's.

All members train at once in the stacked :class:`~bro_console.perception.model.AttachmentNet`: the loss
is the sum of the members' losses, so each member gets exactly its own gradient and its own Adam update,
and each member draws its own example order, cloud subsample and query subsample from its own seed.

Split: by scene seed, with a hash (:func:`split_of`) so a scene never lands in two splits and the split
of a scene does not change when more data is generated. Metrics: attached-class (1) precision and
recall of each member's argmax over every query point of the test scenes, per primitive; "ensemble
average" is their mean over members (the paper's number), "ensemble mean" the argmax of the
members' mean probabilities. Precision with no positive prediction counts as 0.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from bro_console.perception.ensemble import AttachmentEnsemble, subsample_cloud
from bro_console.perception.model import ATTACHED, N_CLASSES, AttachmentNet, ModelConfig, knn_xy

LOG = logging.getLogger(__name__)
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class TrainConfig:
    """Training hyper-parameters.

    Attributes:
        members: N_e; seed: member j's seed is ``seed + j``.
        epochs: passes over the training scenes; lr: Adam learning rate;
        lr_step_epochs, lr_gamma: learning rate x ``lr_gamma`` every ``lr_step_epochs`` epochs.
        attached_weight: cross-entropy weight of class 1 (classes 0 and 2 weigh 1).
        batch_size: scenes per step (per member).
        queries_per_scene: query points drawn per scene and step (None: the whole grid).
        val_fraction, test_fraction: split fractions (by scene seed).
        val_every: epochs between validation passes (and at the last epoch).
        model: the architecture (clouds are capped at its ``n_points`` as at inference; the
            ``global_points`` subset is drawn at random per member, scene and step).
        note: what this preset scaled, for the model card.
    """

    members: int = 20
    seed: int = 0
    epochs: int = 160
    lr: float = 1e-3
    lr_step_epochs: int = 80
    lr_gamma: float = 0.1
    attached_weight: float = 6.0
    batch_size: int = 32
    queries_per_scene: int | None = None
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    val_every: int = 10
    model: ModelConfig = field(default_factory=ModelConfig)
    note: str = ""


_DEV = TrainConfig(
    members=10,
    epochs=20,
    lr_step_epochs=14,
    batch_size=8,
    queries_per_scene=256,
    val_every=4,
    model=ModelConfig(global_points=256),
    note=(
        "scaled for 2 CPU cores: 10 members (paper 20), 20 epochs with lr x0.1 after 14 (paper 160 / 80), "
        "batch 8 scenes, 256 random query points per scene and step (paper: our full grid), global "
        "feature pooled over 256 random cloud points (paper preset: all 2048)"
    ),
)

PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(note="the paper's recipe: 20 members, 160 epochs, lr x0.1 every 80, attached x6"),
    "dev": _DEV,
    # dev's batch and global-point subsample, the paper's 20 members, fewer query points and epochs
    "cpu": replace(
        _DEV,
        members=20,
        epochs=12,
        lr_step_epochs=8,
        queries_per_scene=128,
        val_every=2,
        note=(
            "scaled for one CPU core and a few thousand scenes (~45 min): 20 members (as the paper), 12 epochs "
            "with lr x0.1 after 8 (paper 160 / 80), batch 8 scenes (paper preset 32), 128 random query points "
            "per scene and step (paper: our full grid), global feature pooled over 256 random cloud points "
            "(paper preset: all 2048); Adam, attached weight x6 and architecture unchanged"
        ),
    ),
}


@dataclass
class ExampleSet:
    """Examples stacked for training; query grids padded to the largest N.

    Attributes:
        clouds: (S, n, 3) float32, metres, scene frame.
        queries: (S, N_max, 3) float32; padding rows repeat the grid's centre.
        labels: (S, N_max) int64 in {0, 1, 2}, -1 on padding.
        centres: (S, 2) float32, each grid's (x, y) mean, metres.
        seeds: (S,) int64 scene seeds; primitives: (S,) str.
    """

    clouds: np.ndarray
    queries: np.ndarray
    labels: np.ndarray
    centres: np.ndarray
    seeds: np.ndarray
    primitives: np.ndarray

    def __len__(self) -> int:
        return self.clouds.shape[0]

    def take(self, index: np.ndarray) -> "ExampleSet":
        return ExampleSet(*(getattr(self, f)[index] for f in ("clouds", "queries", "labels", "centres", "seeds", "primitives")))


def load_examples(data: str | Path | list[Path]) -> ExampleSet:
    """Read every ``*.npz`` example under ``data`` (a folder searched recursively, or a list of files)."""
    files = sorted(Path(data).rglob("*.npz")) if not isinstance(data, list) else sorted(data)
    if not files:
        raise ValueError(f"data: no .npz example under {data}")
    items = []
    for f in files:
        with np.load(f) as z:
            items.append((z["cloud"], z["query_points"], z["labels"], int(z["seed"]), str(z["primitive"])))
    n = {it[0].shape for it in items}
    if len(n) != 1:
        raise ValueError(f"data: clouds must all have the same shape, found {sorted(n)}")
    n_max = max(it[1].shape[0] for it in items)
    s = len(items)
    clouds = np.stack([it[0] for it in items]).astype(np.float32)
    queries = np.zeros((s, n_max, 3), np.float32)
    labels = np.full((s, n_max), -1, np.int64)
    centres = np.zeros((s, 2), np.float32)
    for i, (_, q, y, _, _) in enumerate(items):
        centres[i] = q[:, :2].mean(axis=0)
        queries[i, :, :2] = centres[i]
        queries[i, : q.shape[0]] = q
        labels[i, : q.shape[0]] = y
    seeds = np.array([it[3] for it in items], np.int64)
    primitives = np.array([it[4] for it in items])
    return ExampleSet(clouds, queries, labels, centres, seeds, primitives)


def split_of(seeds: np.ndarray, val_fraction: float, test_fraction: float) -> np.ndarray:
    """(S,) split name per scene seed: a fixed hash of the seed, uniform in [0, 1), cut into test | val | train."""
    u = np.array([np.random.SeedSequence([int(s), 0x5EED]).generate_state(1, np.uint32)[0] for s in seeds]) / 2.0**32
    return np.where(u < test_fraction, "test", np.where(u < test_fraction + val_fraction, "val", "train"))


def _loss(logits: torch.Tensor, labels: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Sum over members of each member's class-weighted mean cross-entropy; logits (E, ..., 3), labels (E, ...)."""
    e = logits.shape[0]
    flat = labels.reshape(e, -1)
    ce = torch.nn.functional.cross_entropy(
        logits.reshape(-1, N_CLASSES), flat.reshape(-1), weight=weight, ignore_index=-1, reduction="none"
    ).reshape(e, -1)
    w = torch.where(flat >= 0, weight[flat.clamp(min=0)], torch.zeros_like(ce))
    return (ce.sum(dim=1) / w.sum(dim=1).clamp(min=1e-12)).sum()


def _random_points(clouds: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """A random subset of n points of every cloud (E, B, m, 3) (all of them when m <= n)."""
    if clouds.shape[2] <= n:
        return clouds
    pick = torch.rand(clouds.shape[:3], generator=gen).argsort(dim=-1)[..., :n]
    return torch.gather(clouds, 2, pick.unsqueeze(-1).expand(-1, -1, -1, 3))


def prepare(data: ExampleSet, model: ModelConfig) -> tuple[ExampleSet, np.ndarray]:
    """Clouds capped at ``model.n_points`` exactly as at inference, and every query's k nearest cloud points.

    The neighbours depend only on the scene, so they are found once here instead of once per member and
    step. Returns the capped set and (S, N_max, k) int64 neighbour indices.
    """
    clouds = np.stack([subsample_cloud(c, model.n_points) for c in data.clouds])
    capped = replace(data, clouds=clouds)
    nb = []
    with torch.no_grad():
        for i in range(0, len(data), 64):
            c = torch.from_numpy(clouds[i : i + 64])
            q = torch.from_numpy(data.queries[i : i + 64])
            nb.append(knn_xy(c, q, model.k_neighbours).numpy())
    return capped, np.concatenate(nb)


def _batch(
    data: ExampleSet, neighbours: np.ndarray, idx: np.ndarray, cfg: TrainConfig, gen: torch.Generator, device: torch.device
):
    """Tensors for one step, idx (E, B) scene indices: cloud (E, B, n, 3), its random global subset,
    queries (E, B, N, 3), labels (E, B, N), centres (E, B, 1, 2), neighbours (E*B, N, k)."""
    clouds = torch.from_numpy(data.clouds[idx])
    global_clouds = _random_points(clouds, cfg.model.global_points, gen)
    queries = torch.from_numpy(data.queries[idx])
    labels = torch.from_numpy(data.labels[idx])
    nb = torch.from_numpy(neighbours[idx])
    if cfg.queries_per_scene is not None and cfg.queries_per_scene < labels.shape[-1]:
        score = torch.rand(labels.shape, generator=gen) + (labels < 0).float() * 2.0  # valid points first
        qpick = score.argsort(dim=-1)[..., : cfg.queries_per_scene]
        queries = torch.gather(queries, 2, qpick.unsqueeze(-1).expand(-1, -1, -1, 3))
        labels = torch.gather(labels, 2, qpick)
        nb = torch.gather(nb, 2, qpick.unsqueeze(-1).expand(-1, -1, -1, nb.shape[-1]))
    centres = torch.from_numpy(data.centres[idx]).unsqueeze(-2)
    nb = nb.reshape(-1, *nb.shape[2:])
    return tuple(t.to(device) for t in (clouds, global_clouds, queries, labels, centres, nb))


@dataclass
class EvalResult:
    """Attached-class metrics on a set of scenes.

    Attributes:
        precision, recall: (E,) per member (argmax == 1 vs label == 1, pooled over all query points).
        mean_precision, mean_recall: ensemble average (mean over members).
        ensemble_precision, ensemble_recall: of the argmax of the members' mean probabilities.
        loss: mean over members of the class-weighted cross-entropy.
        scenes, query_points, attached: counts.
    """

    precision: list[float]
    recall: list[float]
    mean_precision: float
    mean_recall: float
    ensemble_precision: float
    ensemble_recall: float
    loss: float
    scenes: int
    query_points: int
    attached: int


def _precision_recall(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    tp = float((pred & truth).sum())
    return (tp / pred.sum() if pred.sum() else 0.0), (tp / truth.sum() if truth.sum() else 0.0)


def evaluate(ensemble: AttachmentEnsemble, data: ExampleSet, attached_weight: float = 6.0) -> EvalResult:
    """Metrics of ``ensemble`` on every scene of ``data``, through the deployed ``predict_proba`` path."""
    probs, labels = [], []
    for i in range(len(data)):
        valid = data.labels[i] >= 0
        probs.append(ensemble.predict_proba(data.clouds[i], data.queries[i][valid]))
        labels.append(data.labels[i][valid])
    p = np.concatenate(probs, axis=1)  # (E, M, 3)
    y = np.concatenate(labels)
    truth = y == ATTACHED
    per = [_precision_recall(p[e].argmax(-1) == ATTACHED, truth) for e in range(p.shape[0])]
    ens = _precision_recall(p.mean(0).argmax(-1) == ATTACHED, truth)
    w = np.array([1.0, attached_weight, 1.0])[y]
    nll = -np.log(np.clip(p[:, np.arange(y.size), y], 1e-12, None))
    loss = float(((nll * w).sum(axis=1) / w.sum()).mean())
    return EvalResult(
        precision=[a for a, _ in per], recall=[b for _, b in per],
        mean_precision=float(np.mean([a for a, _ in per])), mean_recall=float(np.mean([b for _, b in per])),
        ensemble_precision=ens[0], ensemble_recall=ens[1], loss=loss,
        scenes=len(data), query_points=int(y.size), attached=int(truth.sum()),
    )


@dataclass
class TrainResult:
    """What ``train`` produced.

    Attributes:
        ensemble: the trained members.
        history: per epoch ``train_loss``; per validation ``val_epoch``, ``val_loss``, ``val_precision``,
            ``val_recall`` (ensemble averages).
        test: per primitive (and "all") test metrics.
        counts: scenes per split and primitive; seconds: training wall time.
    """

    ensemble: AttachmentEnsemble
    history: dict[str, list[float]]
    test: dict[str, EvalResult]
    counts: dict[str, dict[str, int]]
    seconds: float


def _per_primitive(ensemble: AttachmentEnsemble, data: ExampleSet, weight: float) -> dict[str, EvalResult]:
    out: dict[str, EvalResult] = {}
    if len(data) == 0:
        return out
    for prim in sorted(set(data.primitives.tolist())):
        out[prim] = evaluate(ensemble, data.take(np.flatnonzero(data.primitives == prim)), weight)
    out["all"] = evaluate(ensemble, data, weight)
    return out


def train(data: ExampleSet, cfg: TrainConfig, device: str | None = None, progress: bool = True) -> TrainResult:
    """Train ``cfg.members`` members on the train split of ``data``; validate and test as in the module docstring."""
    from tqdm import tqdm

    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    split = split_of(data.seeds, cfg.val_fraction, cfg.test_fraction)
    parts = {s: data.take(np.flatnonzero(split == s)) for s in SPLITS}
    if len(parts["train"]) == 0:
        raise ValueError("data: the train split is empty (too few scenes)")
    counts = {s: {p: int((parts[s].primitives == p).sum()) for p in sorted(set(data.primitives.tolist()))} for s in SPLITS}
    seeds = [cfg.seed + j for j in range(cfg.members)]
    net = AttachmentNet(cfg.model, seeds).to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
    weight = torch.tensor([1.0, cfg.attached_weight, 1.0], device=dev)
    rngs = [np.random.default_rng([s, 1]) for s in seeds]
    gen = torch.Generator().manual_seed(cfg.seed)
    train_set, neighbours = prepare(parts["train"], cfg.model)
    steps = max(1, len(train_set) // cfg.batch_size)
    history: dict[str, list[float]] = {"train_loss": [], "val_epoch": [], "val_loss": [], "val_precision": [], "val_recall": []}
    t0 = time.perf_counter()
    bar = tqdm(range(cfg.epochs), desc="train", disable=not progress)
    for epoch in bar:
        net.train()
        order = np.stack([r.permutation(len(train_set)) for r in rngs])  # (E, S): each member its own order
        total = 0.0
        for step in range(steps):
            idx = order[:, step * cfg.batch_size : (step + 1) * cfg.batch_size]
            clouds, global_clouds, queries, labels, centres, nb = _batch(train_set, neighbours, idx, cfg, gen, dev)
            logits = net(clouds, queries, centre=centres, global_cloud=global_clouds, neighbours=nb)
            loss = _loss(logits, labels, weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() / cfg.members
        sched.step()
        history["train_loss"].append(total / steps)
        if len(parts["val"]) and ((epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs):
            v = evaluate(AttachmentEnsemble(net, device=dev), parts["val"], cfg.attached_weight)
            net.train()
            for k, val in (("val_epoch", epoch + 1), ("val_loss", v.loss), ("val_precision", v.mean_precision), ("val_recall", v.mean_recall)):
                history[k].append(float(val))
            bar.set_postfix(loss=f"{total / steps:.3f}", val_p=f"{v.mean_precision:.3f}", val_r=f"{v.mean_recall:.3f}")
    seconds = time.perf_counter() - t0
    ensemble = AttachmentEnsemble(net.cpu())
    test = _per_primitive(ensemble, parts["test"], cfg.attached_weight)
    return TrainResult(ensemble, history, test, counts, seconds)


def plot_history(history: dict[str, list[float]], path: str | Path) -> Path:
    """Training-curve PNG: train / validation loss and validation attached precision / recall."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    epochs = np.arange(1, len(history["train_loss"]) + 1)
    a.plot(epochs, history["train_loss"], label="train (members' mean)")
    if history["val_epoch"]:
        a.plot(history["val_epoch"], history["val_loss"], "o-", label="validation")
        b.plot(history["val_epoch"], history["val_precision"], "o-", label="attached precision")
        b.plot(history["val_epoch"], history["val_recall"], "o-", label="attached recall")
    a.set(xlabel="epoch", ylabel="weighted cross-entropy", title="loss")
    b.set(xlabel="epoch", ylim=(0, 1), title="validation (ensemble average)")
    a.legend()
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def write_outputs(result: TrainResult, cfg: TrainConfig, out_dir: str | Path, preset: str) -> dict:
    """Write ``attachment_ensemble.pt``, ``metrics.json`` and ``training_curve.png`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    weights = result.ensemble.save(out / "attachment_ensemble.pt")
    plot_history(result.history, out / "training_curve.png")
    cfg_dict = asdict(replace(cfg))
    cfg_dict["model"] = cfg.model.to_dict()
    metrics = {
        "preset": preset,
        "config": cfg_dict,
        "counts": result.counts,
        "train_seconds": result.seconds,
        "weights_bytes": weights.stat().st_size,
        "test": {k: asdict(v) for k, v in result.test.items()},
        "history": result.history,
        "paper": {"attached_precision": 0.343, "attached_recall": 0.584},
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics
