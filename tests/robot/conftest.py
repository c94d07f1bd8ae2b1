"""A real ROS master (one per test process, loopback, random port) and the emulator as a child process."""

from __future__ import annotations

import shutil
from collections.abc import Iterator

import pytest

from bro_console.robot.ros_processes import EmulatorProcess, RosMaster, shared_rosmaster


@pytest.fixture(scope="session")
def ros_master() -> Iterator[RosMaster]:
    if shutil.which("rosmaster") is None:
        pytest.skip("rosmaster is not installed (Debian package python3-rosmaster)")
    master = shared_rosmaster()
    yield master
    master.stop()


@pytest.fixture
def emulator(ros_master: RosMaster) -> Iterator[EmulatorProcess]:
    process = EmulatorProcess(ros_master.uri, "PSM1", ("--max-speed", "0.1"))
    process.start()
    yield process
    process.stop()
