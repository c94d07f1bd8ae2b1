"""What the console draws when there is no simulator: the tissue surface as the camera last saw it.

The surface is a height field on the query grid: each grid cell takes the highest observed tissue point
in it (0 where nothing was seen), triangulated two triangles per cell. It is rebuilt from every new
observation; it shows what was seen, not a model of the tissue.
"""

from __future__ import annotations

import numpy as np

from bro_console.camera.frames import CameraPose, RGBDFrame


class ObservedWorld:
    """Height-field surface of the latest observed tissue over the query grid.

    Args:
        frame: a frame of the camera (for its pose and intrinsics).
        query_points: (N, 3) the regular query grid, metres, scene frame, z = 0.
        tissue: (n, 3) the first observed tissue points, metres, scene frame.
    """

    def __init__(self, frame: RGBDFrame, query_points: np.ndarray, tissue: np.ndarray) -> None:
        self.camera = CameraPose(frame.intrinsics, frame.camera_to_scene)
        q = np.asarray(query_points, dtype=np.float64)
        self._xs, self._ys = np.unique(q[:, 0]), np.unique(q[:, 1])
        if len(self._xs) * len(self._ys) != len(q):
            raise ValueError("query_points must be a regular grid (as from query_grid_over)")
        self.update(tissue)

    def update(self, cloud: np.ndarray) -> None:
        """Rebuild the surface from an observed tissue cloud (n, 3), metres, scene frame."""
        nx, ny = len(self._xs), len(self._ys)
        heights = np.zeros((nx, ny))
        cloud = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
        if len(cloud):
            i = np.clip(np.searchsorted(self._xs, cloud[:, 0]), 0, nx - 1)
            j = np.clip(np.searchsorted(self._ys, cloud[:, 1]), 0, ny - 1)
            np.maximum.at(heights, (i, j), np.maximum(cloud[:, 2], 0.0))
        x, y = np.meshgrid(self._xs, self._ys, indexing="ij")
        self._vertices = np.column_stack([x.ravel(), y.ravel(), heights.ravel()])
        index = np.arange(nx * ny).reshape(nx, ny)
        a, b, c, d = index[:-1, :-1].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel(), index[:-1, 1:].ravel()
        self._faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])

    def surface(self) -> tuple[np.ndarray, np.ndarray]:
        """(vertices (V, 3), triangles (F, 3)) of the observed surface."""
        return self._vertices, self._faces
