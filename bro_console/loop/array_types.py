"""The array types that cross the loop port, with their dtypes (a bare ``np.ndarray`` is an explicit Any)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Floats = NDArray[np.float64]
"""float64 values: positions in metres (scene frame), probabilities, variances."""

Mask = NDArray[np.bool_]
"""bool per query point."""

Indices = NDArray[np.int64]
"""int64 indices (query points, mesh vertices)."""
