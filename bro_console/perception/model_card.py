"""MODEL_CARD.md for a trained ensemble, written from the ``metrics.json`` dict of
:func:`bro_console.perception.training.write_outputs`."""

from __future__ import annotations

from pathlib import Path

PAPER_PRECISION, PAPER_RECALL = 0.343, 0.584


def _row(name: str, t: dict) -> str:
    lo_p, hi_p = min(t["precision"]), max(t["precision"])
    lo_r, hi_r = min(t["recall"]), max(t["recall"])
    return (
        f"| {name} | {t['scenes']} | {t['attached']} / {t['query_points']} | {t['mean_precision']:.3f} "
        f"({lo_p:.3f}-{hi_p:.3f}) | {t['mean_recall']:.3f} ({lo_r:.3f}-{hi_r:.3f}) | "
        f"{t['ensemble_precision']:.3f} / {t['ensemble_recall']:.3f} |"
    )


def model_card(metrics: dict, data_note: str = "") -> str:
    """The model card's Markdown text; ``data_note`` (how the data was made) goes under "Data"."""
    cfg = metrics["config"]
    counts = metrics["counts"]
    prims = sorted({p for split in counts.values() for p in split})
    lines = [
        "# Attachment classifier ensemble: model card",
        "",
        "PointNet attachment classifier ensemble (SPEC section 3; `bro_console/perception/model.py`): for a",
        "partial point cloud and the query grid on the resection surface it outputs, per member and query",
        "point, probabilities of {0 not attached, 1 attached, 2 occluded}. Inputs are normalised by",
        f"subtracting the query grid's (x, y) centre (z is kept: the surface is z = 0) and dividing by",
        f"{cfg['model']['scale_m']} m, so the tissue may sit anywhere in the scene frame.",
        "",
        "Load: `AttachmentEnsemble.load()` (needs the repository checkout: `pip install -e .`).",
        "",
        *(["## Data", "", data_note, ""] if data_note else []),
        "## Training",
        "",
        f"- preset `{metrics['preset']}`: {cfg['note']}",
        f"- members {cfg['members']}, epochs {cfg['epochs']}, Adam lr {cfg['lr']} x{cfg['lr_gamma']} every "
        f"{cfg['lr_step_epochs']} epochs, attached class weight x{cfg['attached_weight']}, batch {cfg['batch_size']} "
        f"scenes, query points per scene and step {cfg['queries_per_scene'] or 'all'}",
        f"- architecture: {cfg['model']}",
        f"- training time {metrics['train_seconds']:.0f} s; weights {metrics['weights_bytes'] / 1e6:.2f} MB",
        "- split by scene seed (hash): " + ", ".join(f"{s} {sum(counts[s].values())}" for s in ("train", "val", "test")),
        "",
        "| primitive | train | val | test |",
        "|---|---|---|---|",
        *(f"| {p} | {counts['train'].get(p, 0)} | {counts['val'].get(p, 0)} | {counts['test'].get(p, 0)} |" for p in prims),
        "",
        "## Test metrics (attached class, scenes never seen in training)",
        "",
        "Precision / recall of each member's argmax over every query point of the test scenes; the",
        "ensemble average is the mean over members (the paper's number), the range is min-max over members;",
        "the last column is the argmax of the members' mean probabilities.",
        "",
        "| primitive | scenes | attached / query points | precision (members) | recall (members) | ensemble-mean P / R |",
        "|---|---|---|---|---|---|",
        *(_row(name, t) for name, t in metrics["test"].items()),
        f"| paper (ensemble average) | 801 | | {PAPER_PRECISION} | {PAPER_RECALL} | |",
        "",
        "![training curve](training_curve.png)",
        "",
    ]
    return "\n".join(lines)


def write_model_card(metrics: dict, path: str | Path, data_note: str = "") -> Path:
    """Write :func:`model_card` to ``path``."""
    path = Path(path)
    path.write_text(model_card(metrics, data_note))
    return path
