"""Shared fixtures of the perception tests: small synthetic scenes (a tissue-like slab over a query grid)."""

from __future__ import annotations

import numpy as np
import pytest


def slab_scene(rng: np.random.Generator, n: int = 300, side: int = 12, spacing: float = 0.005):
    """A cloud of a raised slab (x < 0 half lifted) over a side x side query grid, both in metres.

    Returns:
        cloud (n, 3), query_points (side*side, 3) on z = 0.
    """
    g = (np.arange(side) - (side - 1) / 2) * spacing
    x, y = np.meshgrid(g, g)
    queries = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    half = side * spacing / 2
    xy = rng.uniform(-half, half, (n, 2))
    z = np.where(xy[:, 0] < 0, 0.03 + 0.01 * rng.random(n), 0.012 + 0.002 * rng.random(n))
    return np.column_stack([xy, z]), queries


@pytest.fixture
def scene():
    return slab_scene(np.random.default_rng(0))
