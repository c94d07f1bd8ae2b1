"""A tiny study for runner tests: the loop tests' tiny BOX scene and an untrained seeded ensemble."""

from pathlib import Path

import pytest

from bro_console.experiments.config import ClassifierSource, ExperimentConfig

TINY_SCENE = str(Path(__file__).parents[1] / "loop" / "tiny_box.toml")


@pytest.fixture
def untrained() -> ClassifierSource:
    """A real (seeded, untrained) 3-member ensemble: deterministic, meaningless numbers."""
    return ClassifierSource(untrained_members=3)


@pytest.fixture
def tiny_config() -> ExperimentConfig:
    return ExperimentConfig(
        scenes=(TINY_SCENE,), trials=2, steps=3, methods=("ei", "random", "bald"), noise_study=True,
        mc_samples=50, plane_samples=200,
    )


def _run_here(units, source, workers=None):
    """What a pool worker does with ``units`` (one torch thread, :func:`run_unit`), here, one after another."""
    import torch

    from bro_console.experiments.trial import run_unit

    for unit in units:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # as the pool's initializer does: the same numbers
        try:
            result = run_unit(unit, source)
        finally:
            torch.set_num_threads(threads)
        yield result


@pytest.fixture
def run_units_here(monkeypatch):
    """Call it, and from then on ``run_experiment``'s process backend runs its units in the test's own process
    (the same numbers) instead of spawning workers that import torch, open3d and the simulator again (seconds
    per study). For tests of the runner's bookkeeping (resume, time budget, ``runs.json``, comparison); the
    process pool itself runs in ``test_tiny_study_writes_csv_figures_report_and_resumes``, the time-budget
    test's partial study (its queued unit cancelled), the Ray test and the CLI tests."""
    from bro_console.experiments import runner

    def start() -> None:
        monkeypatch.setattr(runner, "run_process_pool", _run_here)
    return start


@pytest.fixture
def units_in_this_process(run_units_here):
    """``run_units_here`` from the start of the test."""
    run_units_here()
