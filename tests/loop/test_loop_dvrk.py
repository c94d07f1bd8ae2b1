"""The loop on the dVRK driver over a real ROS master and the emulated PSM: fault, pause, continue.

The camera is the simulator's (the emulated arm moves no tissue); the arm is the emulator, reached only
through CRTK topics.
"""

import shutil
import threading
import time

import pytest

from bro_console.loop.engine import DissectionLoop
from bro_console.loop.records import SessionInfo
from bro_console.loop.settings import LoopSettings
from bro_console.sim.config import load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.store import SessionStore

pytestmark = pytest.mark.skipif(shutil.which("rosmaster") is None, reason="rosmaster is not installed")


@pytest.fixture(scope="module")
def master():
    from bro_console.robot.ros_processes import shared_rosmaster

    return shared_rosmaster()  # one per test process (rospy allows one node); stopped at exit


def test_emulator_killed_mid_retraction_faults_pauses_and_continues(tmp_path, master, tiny_scene, untrained_ensemble):
    from bro_console.robot.dvrk import DvrkDriver, DvrkDriverConfig
    from bro_console.robot.ros_processes import EmulatorProcess

    emulator = EmulatorProcess(master.uri, "PSM1", ("--max-speed", "0.1"))
    emulator.start()
    try:
        sim = SimulatedDissection.sample(load_scene_config(tiny_scene), 3)
        driver = DvrkDriver.over_ros1("PSM1", observe_frame=sim.observe, config=DvrkDriverConfig())
        store = SessionStore(tmp_path / "s.db")
        info = SessionInfo(scene="tiny", settings={}, seed=1, robot_backend="dvrk-emulator")
        loop = DissectionLoop(driver, untrained_ensemble, sim.query_points,
                              LoopSettings(max_steps=3, mc_samples=50, plane_samples=200, seed=1),
                              store=store, session_info=info)
        proposal = loop.next_retraction
        outcome = {}
        worker = threading.Thread(target=lambda: outcome.setdefault("o", loop.step()))
        worker.start()
        while loop.state != "retracting" and worker.is_alive():
            time.sleep(0.01)
        time.sleep(0.5)  # mid-carry
        killed = time.monotonic()
        emulator.kill()
        worker.join(timeout=30)
        latency = time.monotonic() - killed
        assert not worker.is_alive()
        result = outcome["o"]
        assert result.record is None and "DriverFault" in result.reason
        assert latency < 5.0, f"fault reported {latency:.2f} s after the arm died"
        assert loop.state == "fault" and loop.step_index == 0 and loop.next_retraction is proposal
        assert store.session(loop.session_id).n_steps == 0  # the session file is intact, nothing half-written

        emulator.start()  # the arm is back: the same step goes through
        again = loop.step()
        assert again.record is not None, again.reason
        assert store.session(loop.session_id).n_steps == 1
        assert again.record.extras["executed_q_star"][0] == proposal.q_star_index
    finally:
        emulator.stop()
