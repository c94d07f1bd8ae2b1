"""The console's Registration tab and the tool tip on the camera image (issue 15), from a registration
solved on synthetic measurements of a known truth (tests/registration/test_registration_file.py)."""

import sys
from pathlib import Path

import numpy as np

from bro_console.camera.frames import CameraIntrinsics, RGBDFrame
from bro_console.console.camera_image import camera_panel_images
from bro_console.console.palette import TOOL_CYAN
from bro_console.console.registration_view import registration_markdown
from bro_console.registration.session_check import StartCheck, start_check, tool_tip_pixel
from bro_console.registration.calibration import solve_registration
from bro_console.registration.checks import project_tool_tip, tip_check

sys.path.insert(0, str(Path(__file__).parents[1] / "registration"))
from test_registration_file import truth_and_inputs  # noqa: E402


def test_the_registration_tab_shows_the_residuals_and_the_start_check():
    _, camera_from_arm, inputs = truth_and_inputs(2, wrong=(5,))
    reg = solve_registration(inputs, arm="PSM1", camera_serial="123456")
    home = inputs.tip_poses[0]
    marker = (camera_from_arm @ home @ [0, 0, 0, 1.0])[:3]
    held = registration_markdown(reg, StartCheck(tip_check(reg, marker + [0.0005, 0, 0], home)))
    assert f"RMS {reg.residuals.rms_mm:.2f} mm" in held and "17 of 18 poses" in held and "123456" in held
    assert "registration holds" in held and "Warning" not in held
    moved = registration_markdown(reg, StartCheck(tip_check(reg, marker + [0, 0.005, 0], home)))
    assert "does not hold" in moved and "mm from prediction" in moved and "calibrate again" in moved
    assert "No registration in use" in registration_markdown(None, None)


def test_without_a_dvrk_driver_there_is_no_check_and_no_tool_tip():
    _, _, inputs = truth_and_inputs(3)
    reg = solve_registration(inputs, arm="PSM1", camera_serial=None)
    k = CameraIntrinsics(320, 240, 300.0, 300.0, 160.0, 120.0)
    assert start_check(reg, object()) == StartCheck(None, None)
    assert tool_tip_pixel(reg, object(), k) is None and tool_tip_pixel(None, object(), k) is None


def test_the_tool_tip_is_drawn_where_the_registration_projects_it():
    _, _, inputs = truth_and_inputs(4, noise_m=0.0)
    reg = solve_registration(inputs, arm="PSM1", camera_serial=None)
    k = CameraIntrinsics(320, 240, 300.0, 300.0, 160.0, 120.0)
    uv = project_tool_tip(reg, inputs.tip_poses[0], k)
    assert uv is not None and 0 <= uv[0] < 320 and 0 <= uv[1] < 240
    frame = RGBDFrame(np.zeros((240, 320), np.float32), np.zeros((240, 320, 3), np.uint8), k, np.eye(4))
    rgb, _ = camera_panel_images(frame, tool_tip_uv=uv, min_width=320)
    cyan = np.all(rgb == TOOL_CYAN, axis=-1)
    v, u = np.nonzero(cyan)
    assert cyan.sum() > 10 and abs(np.median(u) - uv[0]) <= 1.0 and abs(np.median(v) - uv[1]) <= 1.0
