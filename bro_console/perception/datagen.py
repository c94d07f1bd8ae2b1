"""Classifier training data on disk: simulated examples (paper Sec. Classifier Training), one file each.

Each example comes from :func:`bro_console.sim.examples.make_training_examples` (random tissue, random
discs, random retraction, the camera's cloud, ground-truth labels). Tissue ``i`` of a run with base seed
``s`` uses the scene seed :func:`example_seed` ``(s, i)`` (a ``numpy.random.SeedSequence`` hash), so the
same ``(scene, s, i, r)`` always gives the same file, and runs with different base seeds do not overlap.
Each tissue is retracted ``retractions`` times (each from rest, one file per retraction r); the planes come
from ``plane_family`` ("centre": the paper's half-planes through the tissue centre, the loop's default;
"free"; or "mix").

Layout of an output folder (``bro-console datagen --scene box --n 2000 --seed 0 --out data/box``)::

    data/box/box_s0_000123_r0.npz   tissue 123, retraction 0, readable with plain ``np.load``:
        cloud          (n, 3) float32   partial point cloud, metres, scene frame (n fixed, 2048 by default)
        query_points   (N, 3) float64   query grid on z = 0, metres, scene frame (N varies with the tissue)
        labels         (N,)   int8      0 not attached, 1 attached, 2 occluded (SPEC section 3)
        truth          (N,)   int8      attachment map y_t in {0, 1}, ignoring visibility
        seed           ()     int64     the scene seed;  index () int64: i
        primitive      ()     str       "box" | "cylinder" | "ellipsoid"
        plane          (3,)   float64   retraction plane (a, b, c);  q_star_index () int64
        plane_family   ()     str       "centre" | "free";  retraction () int64: r
        cloud_points_raw, inverted_elements () int64;  residual_n () float64
    data/box/box_s0_000124_r1.failed   the simulator's error message when that retraction's solve failed
    data/box/manifest_box_s0.json   scene, base seed, n, family, counts, failures, examples per hour
                                    (rewritten at the end of a run)

Every file is written to a temporary name and renamed, so an interrupted run leaves only complete files;
a rerun skips every tissue whose last retraction already has an ``.npz`` or ``.failed`` file (resumable;
a tissue interrupted half-way is simulated again, identically). Work is spread
over local processes (``concurrent.futures.ProcessPoolExecutor``, spawn start, one BLAS thread each) or,
with ``ray_address``, over a Ray cluster.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import BinaryIO

import numpy as np


@dataclass(frozen=True)
class DatagenResult:
    """What a datagen run left in its folder.

    Attributes:
        out_dir: the folder.
        written: tissues simulated by this run; skipped: tissues already on disk.
        failed: ``"<tissue>_r<r>"`` of every retraction whose simulation failed (this run or earlier), sorted.
        examples: ``.npz`` files now in the folder for this (scene, seed) range.
        seconds: wall time of this run; examples_per_hour: examples this run wrote per hour of wall time.
    """

    out_dir: Path
    written: int
    skipped: int
    failed: list[str]
    examples: int
    seconds: float = 0.0
    examples_per_hour: float = 0.0


def example_seed(base_seed: int, index: int) -> int:
    """Scene seed of example ``index`` of a run with ``base_seed``: a 32-bit SeedSequence hash."""
    if base_seed < 0 or index < 0:
        raise ValueError(f"base_seed and index must be >= 0, got {base_seed}, {index}")
    return int(np.random.SeedSequence([int(base_seed), int(index)]).generate_state(1, np.uint32)[0])


def example_stem(scene_name: str, base_seed: int, index: int, retraction: int = 0) -> str:
    """File stem of an example: ``<scene>_s<seed>_<index:06d>_r<retraction>``."""
    return f"{scene_name}_s{base_seed}_{index:06d}_r{retraction}"


def _atomic_write(path: Path, write: Callable[[BinaryIO], object]) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


def generate_one(
    scene: str, base_seed: int, index: int, out_dir: str, n_points: int, plane_family: str = "centre", retractions: int = 1
) -> tuple[int, int]:
    """Simulate tissue ``index`` ``retractions`` times and write one file per retraction (module docstring).

    Returns:
        (index, number of ``.npz`` examples written).
    """
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.examples import make_training_examples

    config = load_scene_config(scene)
    out = Path(out_dir)
    written = 0
    examples = make_training_examples(config, example_seed(base_seed, index), n_points, plane_family, retractions)
    for r, ex in enumerate(examples):
        stem = example_stem(Path(scene).stem, base_seed, index, r)
        if isinstance(ex, Exception):
            message = str(ex).encode()
            _atomic_write(out / f"{stem}.failed", lambda f: f.write(message))
            continue
        arrays = {
            "cloud": np.asarray(ex.cloud, dtype=np.float32),
            "query_points": np.asarray(ex.query_points, dtype=np.float64),
            "labels": np.asarray(ex.labels, dtype=np.int8),
            "truth": np.asarray(ex.truth, dtype=np.int8),
            "seed": np.int64(ex.seed),
            "index": np.int64(index),
            "primitive": np.array(ex.primitive),
            "plane": np.asarray(ex.plane, dtype=np.float64),
            "q_star_index": np.int64(ex.q_star_index),
            "plane_family": np.array(ex.plane_family),
            "retraction": np.int64(ex.retraction),
            "cloud_points_raw": np.int64(ex.cloud_points_raw),
            "inverted_elements": np.int64(ex.inverted_elements),
            "residual_n": np.float64(ex.residual_n),
        }
        _atomic_write(out / f"{stem}.npz", lambda f: np.savez_compressed(f, **arrays))  # type: ignore[arg-type]
        written += 1
    return index, written


def _pending(scene_name: str, base_seed: int, n: int, retractions: int, out_dir: Path) -> list[int]:
    done = {p.stem for p in out_dir.glob(f"{scene_name}_s{base_seed}_*") if p.suffix in (".npz", ".failed")}
    return [i for i in range(n) if example_stem(scene_name, base_seed, i, retractions - 1) not in done]


def _run_local(tasks: list[tuple], workers: int) -> Iterable[tuple[int, int]]:
    if workers == 1:
        for t in tasks:
            yield generate_one(*t)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        for fut in as_completed([pool.submit(generate_one, *t) for t in tasks]):
            yield fut.result()


def _run_ray(tasks: list[tuple], address: str) -> Iterable[tuple[int, int]]:
    import ray

    ray.init(address=None if address == "local" else address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(generate_one)
    pending = [remote.remote(*t) for t in tasks]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        yield ray.get(done[0])


def generate(
    scene: str,
    n: int,
    base_seed: int,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    n_points: int = 2048,
    plane_family: str = "centre",
    retractions: int = 1,
    progress: bool = True,
) -> DatagenResult:
    """Write tissues 0..n-1 of ``scene`` (a preset name or a TOML path) into ``out_dir``, skipping done ones.

    Args:
        scene: "box" | "cylinder" | "ellipsoid" or a scene TOML path (``load_scene_config``).
        n: number of tissues (``n * retractions`` examples); base_seed: the run's seed (:func:`example_seed`).
        out_dir: output folder (created).
        workers: local processes (default: every core); ignored with ``ray_address``.
        ray_address: a Ray cluster address ("auto", "ray://host:10001", or "local" for a local Ray).
        n_points: points per cloud.
        plane_family: "centre" | "free" | "mix" (:mod:`bro_console.sim.examples`).
        retractions: retractions per tissue, each from rest.
        progress: show a tqdm bar.
    """
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.examples import DATAGEN_PLANE_FAMILIES

    if n < 1 or base_seed < 0 or n_points < 1 or retractions < 1:
        raise ValueError(
            f"n, n_points and retractions must be >= 1 and base_seed >= 0, got {n}, {n_points}, {retractions}, {base_seed}"
        )
    if plane_family not in DATAGEN_PLANE_FAMILIES:
        raise ValueError(f"plane_family must be one of {DATAGEN_PLANE_FAMILIES}, got {plane_family!r}")
    load_scene_config(scene)  # fail here, not in every worker, on a bad scene name
    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    scene_name = Path(scene).stem
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    todo = _pending(scene_name, base_seed, n, retractions, out)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # inherited by the spawned workers: one BLAS thread per process
    tasks = [(scene, base_seed, i, str(out), n_points, plane_family, retractions) for i in todo]
    started = time.perf_counter()
    results = _run_ray(tasks, ray_address) if ray_address else _run_local(tasks, workers)
    from tqdm import tqdm

    written_examples = sum(w for _, w in tqdm(results, total=len(tasks), desc=f"datagen {scene_name}", disable=not progress))
    seconds = time.perf_counter() - started
    in_range = [p for p in out.glob(f"{scene_name}_s{base_seed}_*_r*") if int(p.stem.split("_")[-2]) < n]
    failed = sorted("_".join(p.stem.split("_")[-2:]) for p in in_range if p.suffix == ".failed")
    examples = sum(1 for p in in_range if p.suffix == ".npz" and int(p.stem.rsplit("_r", 1)[1]) < retractions)
    rate = written_examples / seconds * 3600.0 if seconds > 0 and written_examples else 0.0
    result = DatagenResult(out, len(tasks), n - len(tasks), failed, examples, seconds, rate)
    manifest = {"scene": scene, "base_seed": base_seed, "n": n, "n_points": n_points,
                "plane_family": plane_family, "retractions": retractions, **asdict(result)}
    manifest["out_dir"] = str(out)
    _atomic_write(out / f"manifest_{scene_name}_s{base_seed}.json", lambda f: f.write(json.dumps(manifest, indent=2).encode()))
    return result
