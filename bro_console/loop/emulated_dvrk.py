"""The loop on the dVRK path without hardware: DvrkDriver over a real ROS master and the emulated PSM.

The arm is reached only through CRTK topics (the same code as for a real dVRK); the camera and the
tissue are the simulator's, which plays the world the emulated arm moves in (the emulated arm moves no
simulated tissue, so the camera sees the tissue at rest). Incisions are the operator's, confirmed at the
loop's cut gate, as on a real robot. Simulation truth (AUPRC)
is not reported: a real robot has none.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.loop.array_types import Floats
from bro_console.loop.composition import LoopParts, build_loop
from bro_console.loop.engine import DissectionLoop
from bro_console.loop.settings import LoopSettings
from bro_console.loop.stages import Classifier
from bro_console.records import SessionInfo, StepStore
from bro_console.registration.calibration import Registration
from bro_console.robot.transport import TransportFactory, ros1_transport

if TYPE_CHECKING:  # imported where they are used: rospy and the simulator load only for this backend
    from bro_console.robot.ros_processes import EmulatorProcess, RosMaster
    from bro_console.sim.dissection import SimulatedDissection


@dataclass
class EmulatedDvrkSession:
    """What :func:`emulated_dvrk_loop` started; :meth:`close` stops the processes it owns."""

    loop: DissectionLoop
    world: SimulatedDissection
    emulator: EmulatorProcess
    owned: list[RosMaster] = field(default_factory=list)

    def close(self) -> None:
        """Stop the emulator (and the ROS master if this session started it)."""
        self.emulator.stop()
        for process in self.owned:
            process.stop()


def calibrated_camera(world: SimulatedDissection, registration: Registration) -> tuple[Callable[[], RGBDFrame], Floats]:
    """The simulator's camera as a calibrated real one would be: each frame carries the registration's
    ``camera_to_scene`` (not the simulator's true pose), and the tissue centre (2,) moved into that frame."""
    estimated_from_true = registration.camera_to_scene @ np.linalg.inv(world.camera.camera_to_scene)
    centre = estimated_from_true @ np.array([*world.tissue_centre(), 0.0, 1.0])

    def observe() -> RGBDFrame:
        return replace(world.observe(), camera_to_scene=registration.camera_to_scene.copy())

    return observe, centre[:2]


def emulated_dvrk_loop(scene: str, seed: int, settings: LoopSettings, store: StepStore | None = None,
                       classifier: Classifier | None = None, master_uri: str | None = None,
                       weights: str | Path | None = None, registration: Registration | None = None,
                       transport: TransportFactory = ros1_transport) -> EmulatedDvrkSession:
    """Start the emulated PSM (and a ROS master unless ``master_uri`` is given) and a loop on DvrkDriver.

    Args:
        scene, seed: the simulated world (camera and tissue) as for :func:`simulated_loop`.
        settings, store, classifier: as for :func:`simulated_loop`.
        master_uri: an already running ROS master (this process may host one rospy node only).
        registration: a calibration measured on the emulator (``bro-console calibrate --robot
            dvrk-emulator``): the driver and the planner use its ``scene_from_arm``, the frames its
            ``camera_to_scene``. None: the simulator's true camera pose and the generated model's placement.
        transport: makes the arm's CRTK transport (ROS 1 by default; the emulator speaks ROS 1).
    """
    from bro_console.robot.dh_kinematics import DhKinematics
    from bro_console.robot.dvrk import DvrkDriver
    from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM
    from bro_console.robot.ros_processes import EmulatorProcess, ros_environment, start_rosmaster
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection

    owned = []
    if master_uri is None:
        master = start_rosmaster()
        owned.append(master)
        master_uri = master.uri
    os.environ.update(ros_environment(master_uri))
    emulator = EmulatorProcess(master_uri, "PSM1")
    try:
        emulator.start()
        world = SimulatedDissection.sample(load_scene_config(scene), seed)
        observe: Callable[[], RGBDFrame] = world.observe
        centre, placement = world.tissue_centre(), DEFAULT_SCENE_FROM_RCM
        if registration is not None:
            (observe, centre), placement = calibrated_camera(world, registration), registration.scene_from_arm
        driver = DvrkDriver(transport("PSM1"), observe_frame=observe, scene_from_arm=placement)
        info = SessionInfo(scene=str(scene), settings={"world_seed": seed}, seed=settings.seed,
                           robot_backend="dvrk-emulator")
        parts = LoopParts(driver, world.query_points, info, centre, DhKinematics(scene_from_base=placement))
        loop = build_loop(parts, settings, store=store, classifier=classifier, weights=weights)
    except BaseException:
        emulator.stop()
        for process in owned:
            process.stop()
        raise
    return EmulatedDvrkSession(loop, world, emulator, owned)
