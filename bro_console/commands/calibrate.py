"""``bro-console calibrate``: register the camera, the arm and the resection surface; write a calibration file.

See :mod:`bro_console.registration.procedure` for what is measured and
:mod:`bro_console.registration.calibration` for the file. With ``--robot dvrk-emulator`` the arm is the
emulated PSM (started here with its own ROS master) placed at a true ``scene_from_arm`` the calibration
does not know (``--arm-placement``), and the camera is the simulator's registration view (surface, tissue,
bead, depth noise, wrong detections); the recovered placement is compared with the truth.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bro_console.cli import SEED, CommandError, UsageError, option_error, real, refuse

HELP = "Register camera, arm and resection surface (tool-tip bead, surface plane): write a calibration file."

EMULATOR_OPTIONS = ("scene", "seed", "arm_placement", "wrong_detections", "depth_noise_mm", "max_speed")
"""The options of ``--robot dvrk-emulator`` (its simulated world)."""


def _offset(text: str) -> tuple[float, float, float]:
    """argparse type: three finite numbers "x,y,z"."""
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"expected three finite numbers x,y,z, got {text!r}")
    return values[0], values[1], values[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", required=True, choices=["dvrk", "dvrk-emulator"],
                        help="dvrk: the arm on the ROS master of ROS_MASTER_URI; dvrk-emulator: the emulated PSM "
                             "(started here) seen by the simulated camera")
    parser.add_argument("--arm", default="PSM1", help="dVRK arm namespace (--robot dvrk; default PSM1)")
    parser.add_argument("--realsense", nargs="?", const="", default=None, metavar="SERIAL",
                        help="the camera is a RealSense (SERIAL, or the first one found)")
    parser.add_argument("--recorded", default=None, metavar="DIR",
                        help="the camera is a recorded folder read in order: frame 0 for the surface, then one "
                             "frame per pose")
    parser.add_argument("--out", required=True, help="the calibration file to write (JSON)")
    parser.add_argument("--accept-plane", action="store_true",
                        help="accept the fitted surface plane without asking (headless)")
    parser.add_argument("--max-rms-mm", type=real(above=0.0), default=2.0,
                        help="refuse to write a calibration whose RMS residual exceeds this (default 2 mm)")
    parser.add_argument("--inlier-threshold-mm", type=real(above=0.0), default=3.0,
                        help="a detection farther than this from the fit is a wrong one (default 3 mm)")
    parser.add_argument("--marker-radius-mm", type=real(above=0.0), default=5.0,
                        help="radius of the green tool-tip bead (default 5 mm)")
    parser.add_argument("--marker-offset-mm", type=_offset, default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                        help="the bead's centre in the tool-tip frame, mm (default 0,0,0: held at the tip)")
    parser.add_argument("--settle", type=real(0.0), default=0.2, help="wait after each move before the frame, s")
    parser.add_argument("--scene", default="box", help="--robot dvrk-emulator: the simulated tissue (default box)")
    parser.add_argument("--seed", type=SEED, default=7, help="--robot dvrk-emulator: scene seed (default 7)")
    parser.add_argument("--arm-placement", default=None, metavar="FILE",
                        help="--robot dvrk-emulator: the arm's true scene_from_arm, a JSON 4x4 (default: the "
                             "generated model's placement)")
    parser.add_argument("--wrong-detections", type=real(0.0, maximum=0.5), default=0.1,
                        help="--robot dvrk-emulator: fraction of frames with a wrong marker (default 0.1)")
    parser.add_argument("--depth-noise-mm", type=real(0.0), default=0.3,
                        help="--robot dvrk-emulator: depth noise standard deviation (default 0.3 mm)")
    parser.add_argument("--max-speed", type=real(above=0.0, maximum=0.1), default=0.02,
                        help="--robot dvrk-emulator: tool-tip speed limit, m/s (default the driver's 0.02)")


def _check(args: argparse.Namespace) -> None:
    """Refuse what does not apply, before anything starts."""
    if args.robot == "dvrk":
        refuse(args, EMULATOR_OPTIONS, "with --robot dvrk (they set up the emulator's simulated world)")
        if (args.realsense is None) == (args.recorded is None):
            raise UsageError("--robot dvrk needs one camera: --realsense [SERIAL] or --recorded DIR")
    else:
        refuse(args, ("arm", "realsense", "recorded"), "with --robot dvrk-emulator (it emulates PSM1 and its "
                                                       "camera is the simulator's)")
    out = Path(args.out)
    if not out.parent.is_dir():
        raise UsageError(f"--out {args.out}: folder {out.parent} does not exist")
    if not args.accept_plane and not sys.stdin.isatty():
        raise UsageError("no terminal to confirm the surface plane on: pass --accept-plane to accept it headless")


def _placement(args: argparse.Namespace) -> np.ndarray:
    from bro_console.camera.calibration import check_rigid_transform
    from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM
    from bro_console.untrusted import read_json

    if args.arm_placement is None:
        return DEFAULT_SCENE_FROM_RCM
    try:
        content = read_json(args.arm_placement, max_bytes=2**20)
        matrix = content["scene_from_arm"] if isinstance(content, dict) else content
        return check_rigid_transform(matrix, "scene_from_arm")
    except (OSError, ValueError, KeyError, TypeError, OverflowError) as error:
        raise option_error("--arm-placement", args.arm_placement, error) from error


def _ask(surface: Any) -> bool:
    print("accept this surface plane? [y/N] ", end="", flush=True)
    return sys.stdin.readline().strip().lower() in ("y", "yes")


def _describe(surface: Any) -> None:
    print(f"surface: plane {surface.n_plane_points} points, camera {surface.camera_height_m * 1e3:.1f} mm above it, "
          f"optical axis {surface.tilt_deg:.1f} deg from its normal; tissue {surface.n_tissue_points} points, "
          f"centre {np.round(surface.tissue_centre * 1e3, 1).tolist()} mm (camera frame)", flush=True)


def _on_pose(index: int, count: int, detection: Any) -> None:
    seen = "not detected" if detection is None else (
        f"marker at {np.round(detection.centre * 1e3, 1).tolist()} mm ({detection.n_points} points)")
    print(f"pose {index + 1}/{count}: {seen}", flush=True)


def _emulated(args: argparse.Namespace, measure: Callable[[Any, Any], Any]) -> tuple[Any, str | None, np.ndarray]:
    """Run ``measure(driver, read_frame)`` on the emulated PSM and the simulated registration view."""
    from bro_console.commands.run import scene_config
    from bro_console.registration.emulated import emulated_marker_camera
    from bro_console.robot.dvrk import DvrkDriver, DvrkDriverConfig
    from bro_console.robot.ros_processes import EmulatorProcess, ros_environment, start_rosmaster
    from bro_console.sim.dissection import SimulatedDissection
    from bro_console.sim.marker import MarkerSimConfig

    config = scene_config(args)
    truth = _placement(args)
    master = start_rosmaster()
    try:
        os.environ.update(ros_environment(master.uri))
        emulator = EmulatorProcess(master.uri, "PSM1", ("--max-speed", str(max(args.max_speed * 2, 0.05))))
        emulator.start()
        try:
            world = SimulatedDissection.sample(config, args.seed)
            driver = DvrkDriver.over_ros1("PSM1", config=DvrkDriverConfig(max_speed_m_s=args.max_speed))
            sim = MarkerSimConfig(bead_radius_m=args.marker_radius_mm * 1e-3, depth_noise_m=args.depth_noise_mm * 1e-3,
                                  wrong_fraction=args.wrong_detections, seed=args.seed)
            read, _ = emulated_marker_camera(world, driver, truth, sim, _marker_offset_m(args))
            return measure(driver, read), None, truth
        finally:
            emulator.stop()
    finally:
        master.stop()


def _real(args: argparse.Namespace, measure: Callable[[Any, Any], Any]) -> tuple[Any, str | None, None]:
    """Run ``measure(driver, read_frame)`` on the dVRK arm ``--arm`` and the camera asked for."""
    from bro_console.robot.dvrk import DvrkDriver

    driver = DvrkDriver.over_ros1(args.arm)
    if args.recorded is not None:
        from bro_console.camera.recorded import RecordedFrames

        try:
            frames = RecordedFrames(args.recorded)
        except ValueError as error:
            raise option_error("--recorded", args.recorded, error) from error
        return measure(driver, frames.read), None, None
    try:
        from bro_console.camera.realsense import RealSenseCamera

        camera = RealSenseCamera.open(np.eye(4), serial=args.realsense or None)
    except (ImportError, RuntimeError) as error:
        raise CommandError(f"--realsense {args.realsense}: {error}") from error
    try:
        return measure(driver, camera.read), args.realsense or None, None
    finally:
        camera.close()


def _marker_offset_m(args: argparse.Namespace) -> tuple[float, float, float]:
    x, y, z = args.marker_offset_mm
    return x * 1e-3, y * 1e-3, z * 1e-3


def _report(registration: Any, truth: np.ndarray | None) -> None:
    r = registration.residuals
    wrong = [i for i, (inlier, e) in enumerate(zip(r.inliers, r.per_point_mm)) if not inlier and e is not None]
    missed = [i for i, e in enumerate(r.per_point_mm) if e is None]
    print(f"residuals: RMS {r.rms_mm:.2f} mm, max {r.max_mm:.2f} mm over {sum(r.inliers)} of {len(r.inliers)} poses"
          + (f"; rejected as wrong detections: poses {[i + 1 for i in wrong]} "
             f"({', '.join(f'{r.per_point_mm[i]:.1f}' for i in wrong)} mm)" if wrong else "")
          + (f"; not detected: poses {[i + 1 for i in missed]}" if missed else ""), flush=True)
    if truth is not None:
        from scipy.spatial.transform import Rotation

        error = np.linalg.inv(truth) @ registration.scene_from_arm
        print(f"emulator truth: scene_from_arm off by {np.linalg.norm(error[:3, 3]) * 1e3:.2f} mm and "
              f"{np.degrees(Rotation.from_matrix(error[:3, :3]).magnitude()):.3f} deg", flush=True)


def run(args: argparse.Namespace) -> int:
    import logging

    from bro_console.registration.calibration import CalibrationError, SolveConfig, save_registration, solve_registration
    from bro_console.registration.procedure import ProcedureConfig, measure_registration
    from bro_console.camera.marker import BeadConfig
    from bro_console.robot.driver import DriverFault

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    _check(args)
    procedure = ProcedureConfig(bead=BeadConfig(radius_m=args.marker_radius_mm * 1e-3),
                                marker_offset_m=_marker_offset_m(args), settle_s=args.settle)

    def accept(surface: Any) -> bool:
        _describe(surface)
        return True if args.accept_plane else _ask(surface)

    def measure(driver: Any, read_frame: Any) -> Any:
        return measure_registration(driver, read_frame, procedure, accept_surface=accept, on_pose=_on_pose)

    try:
        measurement, serial, truth = (_emulated if args.robot == "dvrk-emulator" else _real)(args, measure)
        registration = solve_registration(
            measurement.inputs, arm="PSM1" if args.robot == "dvrk-emulator" else args.arm, camera_serial=serial,
            config=SolveConfig(args.inlier_threshold_mm * 1e-3, max_rms_m=args.max_rms_mm * 1e-3))
    except CalibrationError as error:
        raise CommandError(f"{error} (--out {args.out} not written)") from error
    except (DriverFault, ValueError, RuntimeError, IndexError) as error:  # no arm, no tissue in view, no frames
        raise CommandError(f"--robot {args.robot}: {error}") from error
    _report(registration, truth)
    save_registration(registration, args.out)
    print(f"wrote {args.out}", flush=True)
    return 0
