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

Image = NDArray[np.uint8]
"""uint8 images: (H, W, 3) RGB (or (H, W, 4) RGBA) pixels, 0-255."""

Faces32 = NDArray[np.int32]
"""(F, 3) int32 triangle indices, the layout viser's meshes are given in."""

Colors = NDArray[np.uint8]
"""(n, 3) uint8 RGB colours, one row per point of a cloud."""

Labels = NDArray[np.int64]
"""(N,) int64 class labels per query point (attachment truth y: 0 or 1)."""

Depth = NDArray[np.float32]
"""(H, W) float32 depth image, metres along the optical axis (0 where there is no return)."""
