"""The simulated camera's view for registration: the resection surface, the tissue and the tool-tip bead.

The loop's camera is tissue-segmented (the surface returns no depth, :mod:`bro_console.sim.camera`); a
real camera sees the surface, and registration fits its plane. So this view renders, with the same
:class:`~bro_console.sim.camera.SimCamera`, the surface as a large square at z = 0, the tissue at rest and
a bead (a sphere of :data:`~bro_console.camera.marker.BEAD_RGB`) wherever the caller says the tool tip
truly is, then adds what a real camera and detector add:

- depth noise: each returned depth gets N(0, ``depth_noise_m``^2);
- wrong detections: a fraction ``wrong_fraction`` f of the frames (evenly spread: frame k is wrong when
  round((k + 1) f) > round(k f), rounding halves up, so f = 0.1 makes frames 4, 14, 24, ... wrong) shows
  the bead displaced by a random 1-3 cm, as a reflection or another green object would make a detector
  report; :attr:`MarkerScene.wrong_frames` lists them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from bro_console.camera.frames import RGBDFrame
from bro_console.camera.marker import BEAD_RGB
from bro_console.sim.camera import SimCamera, TriangleMesh

SURFACE_RGB = (95, 100, 115)


@dataclass(frozen=True)
class MarkerSimConfig:
    """What the simulated registration view adds to the scene.

    Attributes:
        bead_radius_m: the bead's radius, metres.
        depth_noise_m: standard deviation of the depth noise, metres.
        wrong_fraction: fraction of frames that show the bead in a wrong place.
        wrong_offset_m: (min, max) distance of a wrong bead from the true one, metres.
        surface_half_size_m: half the side of the rendered surface square, metres.
        seed: seed of the noise and of the wrong offsets.
    """

    bead_radius_m: float = 0.005
    depth_noise_m: float = 0.0003
    wrong_fraction: float = 0.0
    wrong_offset_m: tuple[float, float] = (0.01, 0.03)
    surface_half_size_m: float = 0.4
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.bead_radius_m > 0 and self.depth_noise_m >= 0 and 0 <= self.wrong_fraction < 1):
            raise ValueError(f"need bead_radius_m > 0, depth_noise_m >= 0 and 0 <= wrong_fraction < 1, got {self}")


def _sphere(centre: np.ndarray, radius_m: float) -> TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=radius_m, resolution=24)
    return np.asarray(mesh.vertices) + centre, np.asarray(mesh.triangles)


def _square(half_size_m: float) -> TriangleMesh:
    h = half_size_m
    vertices = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    return vertices, np.array([[0, 1, 2], [0, 2, 3]])


class MarkerScene:
    """Renders registration frames of a fixed tissue (module docstring).

    Args:
        camera: the simulated camera.
        tissue: the tissue's surface mesh at rest, scene frame.
        config: bead, noise and wrong detections.
    """

    def __init__(self, camera: SimCamera, tissue: TriangleMesh, config: MarkerSimConfig = MarkerSimConfig()) -> None:
        self.camera = camera
        self.tissue = tissue
        self.config = config
        self.wrong_frames: list[int] = []
        self._surface = _square(config.surface_half_size_m)
        self._rng = np.random.default_rng(config.seed)
        self._count = 0

    def render(self, bead_centre: np.ndarray | None) -> RGBDFrame:
        """One noisy frame with the bead at ``bead_centre`` ((3,) metres, scene frame; None: no bead).

        Every call counts as a frame for the wrong-detection schedule.
        """
        k, f = self._count, self.config.wrong_fraction
        self._count += 1
        seen: list[tuple[TriangleMesh, tuple[int, int, int]]] = [(self._surface, SURFACE_RGB)]
        if bead_centre is not None:
            centre = np.asarray(bead_centre, dtype=np.float64)
            if math.floor((k + 1) * f + 0.5) > math.floor(k * f + 0.5):
                direction = self._rng.normal(size=3)
                direction[2] = abs(direction[2])  # above the surface, where a wrong green blob can be seen
                centre = centre + direction / np.linalg.norm(direction) * self._rng.uniform(*self.config.wrong_offset_m)
                self.wrong_frames.append(k)
            seen.append((_sphere(centre, self.config.bead_radius_m), BEAD_RGB))
        frame = self.camera.render(self.tissue, seen=seen)
        noise = self._rng.normal(0.0, self.config.depth_noise_m, frame.depth_m.shape)
        depth = np.where(frame.depth_m > 0, frame.depth_m + noise, 0.0).astype(np.float32)
        return RGBDFrame(depth, frame.color, frame.intrinsics, frame.camera_to_scene, frame.timestamp_s)
