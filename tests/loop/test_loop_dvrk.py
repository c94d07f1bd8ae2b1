"""The loop on the dVRK driver and the emulated PSM: fault, pause, continue (over the in-memory CRTK
transport); the console driving it and ``serve --robot dvrk``'s loop over a real ROS master.

The camera is the simulator's (the emulated arm moves no tissue); the arm is the emulator, reached only
through CRTK.
"""

import shutil
import threading
import time

import numpy as np
import pytest
from waits import wait_until

from bro_console.loop.engine import DissectionLoop
from bro_console.records import SessionInfo
from bro_console.loop.settings import LoopSettings
from bro_console.sim.config import load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.store import SessionStore

needs_rosmaster = pytest.mark.skipif(shutil.which("rosmaster") is None, reason="rosmaster is not installed")


@pytest.fixture(scope="module")
def master():
    from bro_console.robot.ros_processes import shared_rosmaster

    return shared_rosmaster()  # one per test process (rospy allows one node); stopped at exit


def test_arm_lost_mid_retraction_faults_pauses_and_continues(tmp_path, tiny_scene, untrained_ensemble):
    from bro_console.robot.dvrk import DvrkDriver, DvrkDriverConfig
    from bro_console.robot.emulator import EmulatorConfig
    from bro_console.robot.memory_transport import InMemoryTransport
    from bro_console.robot.trajectory import JAW_CLOSED_RAD, JAW_OPEN_RAD

    emulator = InMemoryTransport("PSM1", config=EmulatorConfig(max_speed_m_s=0.1))
    try:
        sim = SimulatedDissection.sample(load_scene_config(tiny_scene), 3)
        # 0.05 m/s, not the default 0.02: the tissue is still carried for about 1.7 s after the jaw closes
        # (4.1 s at 0.02), ample for the 10 ms poll below to kill the arm mid-retraction
        driver = DvrkDriver(emulator, observe_frame=sim.observe, config=DvrkDriverConfig(max_speed_m_s=0.05))
        store = SessionStore(tmp_path / "s.db")
        info = SessionInfo(scene="tiny", settings={}, seed=1, robot_backend="dvrk-emulator")
        loop = DissectionLoop(driver, untrained_ensemble, sim.query_points,
                              LoopSettings(max_steps=3, mc_samples=50, plane_samples=200, seed=1),
                              store=store, session_info=info)
        proposal = loop.next_retraction
        outcome = {}
        worker = threading.Thread(target=lambda: outcome.setdefault("o", loop.step()))
        worker.start()
        jaw: list[float] = []

        def carrying() -> bool:  # retracting, the jaw opened for the grasp and closed on the tissue again
            assert worker.is_alive(), outcome
            state = emulator.jaw_measured_js()
            jaw.append(0.0 if state is None else float(state.positions[0]))
            return loop.state == "retracting" and max(jaw) > JAW_OPEN_RAD - 0.05 and jaw[-1] < JAW_CLOSED_RAD + 0.05

        wait_until(carrying, 60.0, "the arm carrying the tissue", poll_s=0.01)
        killed = time.monotonic()
        emulator.kill_arm()
        worker.join(timeout=30)
        latency = time.monotonic() - killed
        assert not worker.is_alive()
        result = outcome["o"]
        assert result.record is None and "DriverFault" in result.reason
        assert latency < 5.0, f"fault reported {latency:.2f} s after the arm died"
        assert loop.state == "fault" and loop.step_index == 0 and loop.next_retraction is proposal
        assert store.session(loop.session_id).n_steps == 0  # the session file is intact, nothing half-written

        emulator.start_arm()  # the arm is back: the same step goes through
        again = loop.step()
        assert again.record is not None, again.reason
        assert store.session(loop.session_id).n_steps == 1
        assert again.record.executed.q_star_index == proposal.q_star_index
    finally:
        emulator.close()


def _record_with_table(sim, folder, n_frames=2):
    """Write the simulated camera's frames, with the resection surface (a table) in view as a real camera
    has it, as a recording (depth_NNNN.npy in metres + camera.json)."""
    import json

    frame = sim.observe()
    k, pose = frame.intrinsics, frame.camera_to_scene
    v, u = np.mgrid[0:k.height, 0:k.width]
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], -1) @ pose[:3, :3].T
    table = -pose[2, 3] / rays[..., 2]
    depth = np.where(frame.depth_m > 0, frame.depth_m, np.where(table > 0, table, 0.0)).astype(np.float32)
    folder.mkdir()
    for i in range(n_frames):
        np.save(folder / f"depth_{i:04d}.npy", depth)
    (folder / "camera.json").write_text(json.dumps({
        "intrinsics": {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "camera_to_scene": pose.tolist()}))


@needs_rosmaster
def test_real_dvrk_path_with_a_recorded_camera(tmp_path, master, tiny_scene, untrained_ensemble):
    """``serve --robot dvrk``'s loop: query grid from the segmented first frame, the arm over CRTK."""
    import itertools

    from bro_console.camera.recorded import RecordedFrames
    from bro_console.console.app import Console
    from bro_console.console.controller import ConsoleController
    from bro_console.loop.gates import Decision
    from bro_console.loop.real_dvrk import dvrk_loop
    from bro_console.loop.runner import LoopRunner
    from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM
    from bro_console.robot.ros_processes import EmulatorProcess

    sim = SimulatedDissection.sample(load_scene_config(tiny_scene), 3)
    _record_with_table(sim, tmp_path / "rec")
    frames = RecordedFrames(tmp_path / "rec")
    order = itertools.cycle(range(len(frames)))
    emulator = EmulatorProcess(master.uri, "PSM1", ("--max-speed", "0.1"))
    emulator.start()
    try:
        store = SessionStore(tmp_path / "s.db")
        settings = LoopSettings(mode="supervised", max_steps=2, mc_samples=50, plane_samples=200, seed=1, confirm_empty_incisions=True)
        session = dvrk_loop(lambda: frames[next(order)], settings, store=store, classifier=untrained_ensemble,
                            scene_from_arm=DEFAULT_SCENE_FROM_RCM)  # the emulator's placement
        loop = session.loop
        # The grid covers the tissue's footprint (the simulated grid's extent) to within a grid cell.
        lo, hi = loop.query_points[:, :2].min(axis=0), loop.query_points[:, :2].max(axis=0)
        s_lo, s_hi = sim.query_points[:, :2].min(axis=0), sim.query_points[:, :2].max(axis=0)
        assert np.all(lo <= s_lo + 0.011) and np.all(hi >= s_hi - 0.011)
        console = Console(on_command=lambda c: None, port=0, print_url=False)
        controller = ConsoleController(LoopRunner(loop, store, world=session.world), console)
        assert controller.live_view().tissue_vertices.shape[0] == len(loop.query_points)
        worker = threading.Thread(target=loop.step)
        worker.start()
        try:
            for gate, kind in (("retraction", "approve"), ("incision", "skip")):
                def at_gate(gate: str = gate) -> bool:
                    assert worker.is_alive(), f"the step ended before the {gate} gate"
                    return loop.pending()[0] == gate

                wait_until(at_gate, 60.0, f"the {gate} gate")
                assert loop.submit(Decision(gate, kind, "test")).accepted
            worker.join(timeout=60)
            assert store.session(loop.session_id).n_steps == 1
            record = store.step(loop.session_id, 0)
            assert record.driver_state["driver"] == "DvrkDriver" and record.metrics.auprc is None
            assert record.cloud[:, 2].min() > 0.0  # segmented: no table points reach the classifier
        finally:
            loop.emergency_stop()
            worker.join(timeout=10)
            console.stop()
            loop.events.close()
    finally:
        emulator.stop()
