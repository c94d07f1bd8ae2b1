"""The registration camera of the emulated dVRK: the simulator's view with the bead where the tool truly is.

The emulated arm reports ``measured_cp`` in its base frame; the world places that base at a true
``scene_from_arm`` (for tests, a random rigid transform) that the calibration does not know. The bead's
true centre is scene_from_arm P m (P the arm's current ``measured_cp``, exact on the emulator, m the
marker offset), rendered by :class:`~bro_console.sim.marker.MarkerScene` with its depth noise and wrong
detections.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.camera.calibration import check_rigid_transform
from bro_console.robot.dvrk import DvrkDriver
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.marker import MarkerScene, MarkerSimConfig


def perturbed_placement(nominal: np.ndarray, rng: np.random.Generator, *, translation_m: float = 0.01,
                        rotation_deg: float = 5.0) -> np.ndarray:
    """A random rigid placement near ``nominal`` ((4, 4)): the nominal one followed by a rotation of up to
    ``rotation_deg`` about a random axis and a shift of up to ``translation_m`` (uniform, scene frame)."""
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(0, rotation_deg))).as_matrix()
    direction = rng.normal(size=3)
    delta[:3, 3] = direction / np.linalg.norm(direction) * rng.uniform(0, translation_m)
    return delta @ np.asarray(nominal, dtype=np.float64)


def emulated_marker_camera(world: SimulatedDissection, driver: DvrkDriver, true_scene_from_arm: np.ndarray,
                           config: MarkerSimConfig = MarkerSimConfig(),
                           marker_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                           ) -> tuple[Callable[[], RGBDFrame], MarkerScene]:
    """``read_frame`` for :func:`~bro_console.registration.procedure.measure_registration` on the emulator,
    and the :class:`MarkerScene` behind it (its ``wrong_frames`` say which frames were made wrong)."""
    truth = check_rigid_transform(true_scene_from_arm, "true_scene_from_arm")
    scene = MarkerScene(world.camera, world.surface(), config)
    offset = np.append(np.asarray(marker_offset_m, dtype=np.float64), 1.0)

    def read() -> RGBDFrame:
        return scene.render((truth @ driver.measured_cp() @ offset)[:3])

    return read, scene
