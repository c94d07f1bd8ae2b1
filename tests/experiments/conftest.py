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
