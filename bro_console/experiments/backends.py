"""Where units run: a local process pool over the machine's cores, or Ray tasks on a cluster.

Both run the same :func:`~bro_console.experiments.trial.run_unit` with torch limited to one thread per
worker, so a unit gives the same numbers on either backend (only its timings differ). Results are
yielded as they finish; the caller writes each one to disk at once, so an interrupted study loses only
the units in flight.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Generator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed

from bro_console.experiments.config import ClassifierSource, TrialUnit
from bro_console.experiments.trial import TrialResult, run_unit


def _single_threaded() -> None:
    import torch

    torch.set_num_threads(1)


def _run_single_threaded(unit: TrialUnit, source: ClassifierSource) -> TrialResult:
    _single_threaded()
    return run_unit(unit, source)


def default_workers() -> int:
    """One worker per core available to this process."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def run_process_pool(
    units: Sequence[TrialUnit], source: ClassifierSource, workers: int | None = None
) -> Generator[TrialResult, None, None]:
    """Run ``units`` in ``workers`` spawned processes (default: one per core); yield results as they finish."""
    if not units:
        return
    workers = default_workers() if workers is None else workers
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    # spawn, not fork: a forked torch / OpenMP runtime can deadlock in the child.
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(min(workers, len(units)), mp_context=context, initializer=_single_threaded) as pool:
        futures = [pool.submit(run_unit, unit, source) for unit in units]
        try:
            for future in as_completed(futures):
                yield future.result()
        finally:
            for future in futures:
                future.cancel()


def run_ray(units: Sequence[TrialUnit], source: ClassifierSource, address: str | None = None) -> Generator[TrialResult, None, None]:
    """Run ``units`` as Ray tasks (one CPU each); yield results as they finish.

    Args:
        address: ``"auto"``, ``"HOST:PORT"`` or ``"ray://HOST:PORT"`` of a running cluster; None starts a
            local Ray (or reuses the one this process already initialised). The cluster's workers must
            have bro-console installed (same code, same ensemble weights).
    """
    import ray

    if not units:
        return
    if not ray.is_initialized():
        ray.init(address=address)
    task = ray.remote(num_cpus=1)(_run_single_threaded)
    pending = [task.remote(unit, source) for unit in units]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        for ref in pending:
            ray.cancel(ref)
