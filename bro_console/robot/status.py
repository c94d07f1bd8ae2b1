"""What the arm is doing, read from any driver, for the console's arm panel.

A :class:`ArmReadout` holds the measured joints against their limits, the tool tip's pose and the jaw,
and the driver's operating state in the dVRK console's words (ENABLED, DISABLED, FAULT, ...). Reading
never commands the arm; a driver that does not answer gives a readout naming that, not an exception.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bro_console.robot.dvrk import DvrkDriver
from bro_console.robot.ik import SerialKinematics
from bro_console.robot.sim_driver import SimDriver


@dataclass(frozen=True)
class ArmReadout:
    """One reading of the arm.

    Attributes:
        joint_names: the arm's joints, DH order.
        joints: (6,) rad (m for the insertion joint), or None when no joint state arrived.
        lower, upper: (6,) the joint limits of the kinematics model.
        tool_to_scene: (4, 4) tool-tip pose in the scene frame (measured_cp on a dVRK, forward kinematics
            of the joints otherwise), or None.
        jaw_rad: jaw angle, rad, or None.
        state: operating state, e.g. "ENABLED", "HOLDING", "E-STOPPED", "DISABLED", "NO DATA".
        fault: the last fault in words, or None.
    """

    joint_names: tuple[str, ...]
    joints: np.ndarray | None
    lower: np.ndarray
    upper: np.ndarray
    tool_to_scene: np.ndarray | None
    jaw_rad: float | None
    state: str
    fault: str | None = None

    @property
    def prismatic(self) -> tuple[bool, ...]:
        """Which joints are prismatic (metres): the PSM's insertion joint, the third."""
        return tuple(i == 2 for i in range(len(self.joint_names)))


def read_arm(driver: object, kinematics: SerialKinematics, fault: str | None = None) -> ArmReadout:
    """Read ``driver``'s arm now (never moves it; a failed read is reported in the readout)."""
    limits = kinematics.limits
    names = tuple(limits.names)
    try:
        state = driver.joint_state()  # type: ignore[attr-defined]  # every RobotDriver has it
    except Exception as error:  # the arm is not answering: say so rather than draw a stale arm
        return ArmReadout(names, None, limits.lower, limits.upper, None, None, "NO DATA", fault or str(error))
    joints = np.asarray(state.positions, dtype=np.float64)
    tool = None
    try:
        tool = driver.tool_pose() if isinstance(driver, DvrkDriver) else kinematics.forward(joints)
    except Exception:  # off the model or stale: the joints are still worth showing
        tool = None
    return ArmReadout(names, joints, limits.lower, limits.upper, tool, float(state.jaw_rad),
                      _operating_state(driver), fault)


def _operating_state(driver: object) -> str:
    if isinstance(driver, DvrkDriver):
        try:
            reported = driver.transport.operating_state()
        except Exception:
            return "NO DATA"
        if reported is None:
            return "NO DATA"
        homed = "homed" if reported.is_homed else "not homed"
        return f"{reported.state} ({homed}{', busy' if reported.is_busy else ''})"
    if isinstance(driver, SimDriver):
        if driver.stopped:
            return "E-STOPPED"
        return "HOLDING" if driver.holding else "ENABLED"
    return "UNKNOWN"
