"""End to end on the real simulator: datagen (parallel, deterministic, resumable) -> train -> held-out test."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from bro_console.cli import main
from bro_console.perception.datagen import example_seed, generate
from bro_console.perception.ensemble import AttachmentEnsemble
from bro_console.perception.training import PRESETS, load_examples, split_of

ROOT = Path(__file__).resolve().parents[2]


def tiny_scene(tmp_path: Path) -> str:
    """The ellipsoid preset with a coarse mesh and a small camera image, so one example takes ~1 s."""
    text = re.sub(r"target_tets = \d+", "target_tets = 100", (ROOT / "scenes" / "ellipsoid.toml").read_text())
    for old, new in (("width = 320", "width = 96"), ("height = 240", "height = 72")):
        text = text.replace(old, new)
    assert "target_tets = 100" in text and "width = 96" in text and "height = 72" in text
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return str(path)


def test_example_seeds_are_distinct_and_stable():
    seeds = [example_seed(0, i) for i in range(1000)]
    assert len(set(seeds)) == 1000 and seeds[:2] == [example_seed(0, 0), example_seed(0, 1)]
    assert example_seed(1, 0) != example_seed(0, 0)
    with pytest.raises(ValueError):
        example_seed(-1, 0)


def test_split_by_scene_seed_is_a_fixed_hash():
    seeds = np.arange(4000)
    split = split_of(seeds, 0.1, 0.1)
    assert abs((split == "test").mean() - 0.1) < 0.02 and abs((split == "val").mean() - 0.1) < 0.02
    np.testing.assert_array_equal(split_of(seeds[::-1], 0.1, 0.1), split[::-1])


def test_cpu_preset_keeps_the_papers_ensemble_and_loss_and_scales_the_schedule():
    paper, cpu = PRESETS["paper"], PRESETS["cpu"]
    assert cpu.members == paper.members == 20
    assert (cpu.lr, cpu.lr_gamma, cpu.attached_weight, cpu.model.point_channels) == (
        paper.lr, paper.lr_gamma, paper.attached_weight, paper.model.point_channels)
    assert cpu.epochs < paper.epochs and cpu.lr_step_epochs < cpu.epochs and cpu.queries_per_scene == 128


def test_datagen_then_train_learns_better_than_chance(tmp_path):
    scene = tiny_scene(tmp_path)
    data = tmp_path / "data"
    assert main(["datagen", "--scene", scene, "--n", "10", "--seed", "3", "--out", str(data), "--workers", "2",
                 "--points", "512", "--no-progress"]) == 0
    files = sorted(data.glob("tiny_s3_*.npz"))
    failed = sorted(data.glob("tiny_s3_*.failed"))
    assert len(files) + len(failed) == 10 and len(files) >= 6
    with np.load(files[0]) as z:
        assert z["cloud"].shape == (512, 3) and z["query_points"].shape[1] == 3
        assert z["labels"].shape == (z["query_points"].shape[0],) and set(np.unique(z["labels"])) <= {0, 1, 2}
        first = {k: z[k] for k in z.files}
    manifest = json.loads((data / "manifest_tiny_s3.json").read_text())
    assert manifest["examples"] == len(files) and manifest["failed"] == [int(f.stem[-6:]) for f in failed]

    # resumable: nothing to do again; a deleted file is simulated again, bit for bit
    files[0].unlink()
    again = generate(scene, 10, 3, data, workers=1, n_points=512, progress=False)
    assert again.written == 1 and again.skipped == 9
    with np.load(files[0]) as z:
        for k, v in first.items():
            np.testing.assert_array_equal(z[k], v)

    held_out = tmp_path / "held_out"
    generate(scene, 4, 99, held_out, workers=1, n_points=512, progress=False)

    model = tmp_path / "model"
    assert main(["train", "--data", str(data), "--out", str(model), "--preset", "dev", "--members", "3",
                 "--epochs", "40", "--lr", "0.003", "--lr-step-epochs", "30", "--batch-size", "2", "--queries-per-scene", "128",
                 "--no-progress"]) == 0
    for name in ("attachment_ensemble.pt", "metrics.json", "training_curve.png", "MODEL_CARD.md"):
        assert (model / name).is_file()
    metrics = json.loads((model / "metrics.json").read_text())
    assert metrics["history"]["train_loss"][-1] < 0.8 * metrics["history"]["train_loss"][0]

    ensemble = AttachmentEnsemble.load(model / "attachment_ensemble.pt")
    train_labels = load_examples(data).labels
    prior = np.bincount(train_labels[train_labels >= 0], minlength=3) / (train_labels >= 0).sum()
    test = load_examples(held_out)
    correct = total = majority = 0
    nll = prior_nll = 0.0
    for i in range(len(test)):
        valid = test.labels[i] >= 0
        y = test.labels[i][valid]
        p = ensemble.predict_proba(test.clouds[i], test.queries[i][valid]).mean(0)
        correct += int((p.argmax(-1) == y).sum())
        majority += int(np.bincount(y, minlength=3).max())
        total += y.size
        nll -= float(np.log(p[np.arange(y.size), y]).sum())
        prior_nll -= float(np.log(prior[y]).sum())
    # better than chance on scenes it never saw: beats always answering the majority class, and the
    # class-prior predictor's cross-entropy (measured 0.73 vs 0.66 and 0.73 vs 0.85)
    assert correct / total > majority / total + 0.03, (correct / total, majority / total)
    assert nll < prior_nll


@pytest.mark.slow
def test_ray_backend_writes_the_same_examples_as_local_processes(tmp_path):
    pytest.importorskip("ray")
    scene = tiny_scene(tmp_path)
    generate(scene, 3, 5, tmp_path / "local", workers=1, n_points=256, progress=False)
    generate(scene, 3, 5, tmp_path / "ray", ray_address="local", n_points=256, progress=False)
    local = sorted((tmp_path / "local").glob("*.npz"))
    assert [p.name for p in local] == sorted(p.name for p in (tmp_path / "ray").glob("*.npz"))
    for p in local:
        with np.load(p) as a, np.load(tmp_path / "ray" / p.name) as b:
            np.testing.assert_array_equal(a["cloud"], b["cloud"])
            np.testing.assert_array_equal(a["labels"], b["labels"])
