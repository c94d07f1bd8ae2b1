"""Fixtures shared by every area: a tiny scene and a real (untrained, seeded) PointNet ensemble."""

from pathlib import Path

import pytest

TINY_SCENE = str(Path(__file__).parent / "loop" / "tiny_box.toml")


@pytest.fixture(scope="session")
def untrained_ensemble():
    """A real AttachmentEnsemble with seeded random weights: a deterministic, if poor, classifier."""
    from bro_console.perception.ensemble import AttachmentEnsemble
    from bro_console.perception.model import AttachmentNet, ModelConfig

    return AttachmentEnsemble(AttachmentNet(ModelConfig(), [0, 1, 2]))


@pytest.fixture
def tiny_scene() -> str:
    return TINY_SCENE
