"""A local Ray cluster gives the same numbers as the process pool for the same seeds."""

from dataclasses import asdict, replace

import pytest

from bro_console.experiments.results_io import read_steps_csv
from bro_console.experiments.runner import run_experiment


def _numbers(path):
    return [{k: v for k, v in asdict(row).items() if k != "seconds"} for row in read_steps_csv(path)]


def test_ray_matches_the_process_pool(tmp_path, tiny_config, untrained, run_units_here):
    ray = pytest.importorskip("ray")
    config = replace(tiny_config, trials=1, methods=("ei", "bald"))
    # the pool's numbers, computed in this process (test_tiny_study_writes_csv_figures_report_and_resumes
    # checks that this process and the pool's workers give the same numbers, every method)
    run_units_here()
    here = run_experiment(config, tmp_path / "here", untrained, workers=2, progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = run_experiment(config, tmp_path / "ray", untrained, backend="ray", progress=False)
    finally:
        ray.shutdown()
    assert on_ray.units_run == here.units_run == 3 and not on_ray.failures
    assert _numbers(on_ray.steps_csv) == _numbers(here.steps_csv)
    assert "Ray tasks" in on_ray.report.read_text()
