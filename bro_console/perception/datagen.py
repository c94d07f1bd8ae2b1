"""Classifier training data on disk: simulated examples (paper Sec. Classifier Training), one file each.

Each example comes from :func:`bro_console.sim.examples.make_training_example` (random tissue, random
discs, random retraction, the camera's cloud, ground-truth labels). Example ``i`` of a run with base seed
``s`` uses the scene seed :func:`example_seed` ``(s, i)`` (a ``numpy.random.SeedSequence`` hash), so the
same ``(scene, s, i)`` always gives the same file, and runs with different base seeds do not overlap.

Layout of an output folder (``bro-console datagen --scene box --n 2000 --seed 0 --out data/box``)::

    data/box/box_s0_000123.npz      example 123, readable with plain ``np.load``:
        cloud          (n, 3) float32   partial point cloud, metres, scene frame (n fixed, 2048 by default)
        query_points   (N, 3) float64   query grid on z = 0, metres, scene frame (N varies with the tissue)
        labels         (N,)   int8      0 not attached, 1 attached, 2 occluded (SPEC section 3)
        truth          (N,)   int8      attachment map y_t in {0, 1}, ignoring visibility
        seed           ()     int64     the scene seed;  index () int64: i
        primitive      ()     str       "box" | "cylinder" | "ellipsoid"
        plane          (3,)   float64   retraction plane (a, b, c);  q_star_index () int64
        cloud_points_raw, inverted_elements () int64;  residual_n () float64
    data/box/box_s0_000124.failed   the simulator's error message when that example's solve failed
    data/box/manifest_box_s0.json   scene, base seed, n, counts, failures (rewritten at the end of a run)

Every file is written to a temporary name and renamed, so an interrupted run leaves only complete files;
a rerun skips every index that already has an ``.npz`` or ``.failed`` file (resumable). Work is spread
over local processes (``concurrent.futures.ProcessPoolExecutor``, spawn start, one BLAS thread each) or,
with ``ray_address``, over a Ray cluster.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class DatagenResult:
    """What a datagen run left in its folder.

    Attributes:
        out_dir: the folder.
        written: examples simulated by this run; skipped: indices already on disk.
        failed: indices whose simulation failed (this run or earlier), sorted.
        examples: ``.npz`` files now in the folder for this (scene, seed) range.
    """

    out_dir: Path
    written: int
    skipped: int
    failed: list[int]
    examples: int


def example_seed(base_seed: int, index: int) -> int:
    """Scene seed of example ``index`` of a run with ``base_seed``: a 32-bit SeedSequence hash."""
    if base_seed < 0 or index < 0:
        raise ValueError(f"base_seed and index must be >= 0, got {base_seed}, {index}")
    return int(np.random.SeedSequence([int(base_seed), int(index)]).generate_state(1, np.uint32)[0])


def example_stem(scene_name: str, base_seed: int, index: int) -> str:
    """File stem of an example: ``<scene>_s<seed>_<index:06d>``."""
    return f"{scene_name}_s{base_seed}_{index:06d}"


def _atomic_write(path: Path, write: Callable[[object], None]) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        write(f)
    os.replace(tmp, path)


def generate_one(scene: str, base_seed: int, index: int, out_dir: str, n_points: int) -> tuple[int, str | None]:
    """Simulate example ``index`` and write it (module docstring); returns (index, error or None)."""
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.errors import SimulationError
    from bro_console.sim.examples import make_training_example

    config = load_scene_config(scene)
    stem = example_stem(Path(scene).stem, base_seed, index)
    out = Path(out_dir)
    try:
        ex = make_training_example(config, example_seed(base_seed, index), n_points=n_points)
    except SimulationError as err:
        _atomic_write(out / f"{stem}.failed", lambda f: f.write(str(err).encode()))
        return index, str(err)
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
        "cloud_points_raw": np.int64(ex.cloud_points_raw),
        "inverted_elements": np.int64(ex.inverted_elements),
        "residual_n": np.float64(ex.residual_n),
    }
    _atomic_write(out / f"{stem}.npz", lambda f: np.savez_compressed(f, **arrays))
    return index, None


def _pending(scene_name: str, base_seed: int, n: int, out_dir: Path) -> list[int]:
    done = {p.stem for p in out_dir.glob(f"{scene_name}_s{base_seed}_*") if p.suffix in (".npz", ".failed")}
    return [i for i in range(n) if example_stem(scene_name, base_seed, i) not in done]


def _run_local(tasks: list[tuple], workers: int) -> Iterable[tuple[int, str | None]]:
    if workers == 1:
        for t in tasks:
            yield generate_one(*t)
        return
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        for fut in as_completed([pool.submit(generate_one, *t) for t in tasks]):
            yield fut.result()


def _run_ray(tasks: list[tuple], address: str) -> Iterable[tuple[int, str | None]]:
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
    progress: bool = True,
) -> DatagenResult:
    """Write examples 0..n-1 of ``scene`` (a preset name or a TOML path) into ``out_dir``, skipping done ones.

    Args:
        scene: "box" | "cylinder" | "ellipsoid" or a scene TOML path (``load_scene_config``).
        n: number of examples; base_seed: the run's seed (see :func:`example_seed`).
        out_dir: output folder (created).
        workers: local processes (default: every core); ignored with ``ray_address``.
        ray_address: a Ray cluster address ("auto", "ray://host:10001", or "local" for a local Ray).
        n_points: points per cloud.
        progress: show a tqdm bar.
    """
    from bro_console.sim.config import load_scene_config

    if n < 1 or base_seed < 0 or n_points < 1:
        raise ValueError(f"n and n_points must be >= 1 and base_seed >= 0, got {n}, {n_points}, {base_seed}")
    load_scene_config(scene)  # fail here, not in every worker, on a bad scene name
    workers = (os.cpu_count() or 1) if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    scene_name = Path(scene).stem
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    todo = _pending(scene_name, base_seed, n, out)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # inherited by the spawned workers: one BLAS thread per process
    tasks = [(scene, base_seed, i, str(out), n_points) for i in todo]
    results = _run_ray(tasks, ray_address) if ray_address else _run_local(tasks, workers)
    from tqdm import tqdm

    for _ in tqdm(results, total=len(tasks), desc=f"datagen {scene_name}", disable=not progress):
        pass
    failed = sorted(
        int(p.stem.rsplit("_", 1)[1]) for p in out.glob(f"{scene_name}_s{base_seed}_*.failed")
        if int(p.stem.rsplit("_", 1)[1]) < n
    )
    examples = n - len(_pending(scene_name, base_seed, n, out)) - len(failed)
    result = DatagenResult(out, len(tasks), n - len(tasks), failed, examples)
    manifest = {"scene": scene, "base_seed": base_seed, "n": n, "n_points": n_points, **asdict(result)}
    manifest["out_dir"] = str(out)
    _atomic_write(out / f"manifest_{scene_name}_s{base_seed}.json", lambda f: f.write(json.dumps(manifest, indent=2).encode()))
    return result
