"""Console process memory over a long session: resident memory after 10 and after 200 loop steps.

The console serves a live loop (the real :class:`ConsoleController`, :class:`LoopRunner`, session store and
shipped ensemble) in autonomous mode, redrawing every step as it does for an operator. The backend is a
cheap simulated one: the simulator's camera over a scene at rest and an arm that does nothing (retractions
and incisions are not carried out), so nothing ends the run before ``--steps`` and a step costs the
classifier, the SBHM update and the console, not the FEM (a real 200-step simulated dissection would stop
when every disc is cut, after a handful of steps). Each step still records its full posterior covariance
(N x N; about 8 MB at the box scene's 1,000 query points), so a console that kept every record would grow
by that much per step: ``--keep-records`` is that control (a subscriber that holds every committed
record, as the controller did before it read older steps from the store), run in its own process so the
two numbers can be set side by side. Target: the resident memory after ``--steps`` within 50 MB of that
after ``--early`` steps.

    python benchmarks/bench_console_memory.py [--scene box] [--steps 200] [--early 10] [--keep-records]
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bro_console.camera.frames import RGBDFrame
from bro_console.console.app import Console
from bro_console.console.controller import ConsoleController
from bro_console.console.scene import SceneOptions
from bro_console.loop.composition import LoopParts, build_loop
from bro_console.loop.events import Faulted, StepCommitted
from bro_console.loop.runner import LoopRunner
from bro_console.loop.settings import LoopSettings
from bro_console.records import SessionInfo
from bro_console.robot.driver import IncisionReport, JointState
from bro_console.robot.psm_model import JOINT_NAMES
from bro_console.robot.trajectory import RetractionTrajectory
from bro_console.sim.config import load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.store import SessionStore


class StillArm:
    """A :class:`~bro_console.robot.driver.RobotDriver` over a simulated scene at rest: it observes with the
    simulator's camera and carries out nothing (the cheap backend of this benchmark)."""

    def __init__(self, sim: SimulatedDissection) -> None:
        self._frame = sim.observe()

    def observe(self) -> RGBDFrame:
        return self._frame

    def execute_retraction(self, trajectory: RetractionTrajectory) -> None:
        pass

    def release(self) -> None:
        pass

    def execute_incision(self, points: np.ndarray) -> IncisionReport:
        return IncisionReport(points, False, "robot", "this benchmark's arm does not cut", 0.0)

    def stop(self) -> None:
        pass

    def clear_stop(self) -> None:
        pass

    def joint_state(self) -> JointState:
        return JointState(JOINT_NAMES, np.zeros(6), 0.0, time.monotonic())


def resident_mb() -> float:
    """This process's resident set size, MB (VmRSS of /proc/self/status)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="box")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--early", type=int, default=10)
    parser.add_argument("--session", default=None, help="session store file (default: a temporary one)")
    parser.add_argument("--keep-records", action="store_true", help="control: also hold every committed record")
    args = parser.parse_args()

    sim = SimulatedDissection.sample(load_scene_config(args.scene), 0)
    store = SessionStore(Path(args.session) if args.session else Path(tempfile.mkdtemp()) / "memory.db")
    settings = LoopSettings(mode="autonomous", max_steps=args.steps, seed=1, confirm_empty_incisions=False)
    info = SessionInfo(scene=args.scene, settings={}, seed=1, robot_backend="still-arm")
    loop = build_loop(LoopParts(StillArm(sim), sim.query_points, info), settings, store=store)
    committed: list[int] = []
    kept: list[object] = []  # the control's records
    seen = threading.Condition()

    def on_event(event: object) -> None:
        if isinstance(event, Faulted):  # the runner would wait for Resume: end the benchmark
            print(f"step {event.step} faulted: {event.reason}", flush=True)
        if isinstance(event, StepCommitted) and args.keep_records:
            kept.append(event.record)
        if isinstance(event, (StepCommitted, Faulted)):
            with seen:
                committed.append(event.step if isinstance(event, StepCommitted) else -1)
                seen.notify_all()

    loop.subscribe(on_event)
    console = Console(on_command=lambda c: None, port=0, print_url=False,
                      scene_options=SceneOptions(environment_map=None))
    controller = ConsoleController(LoopRunner(loop, store, world=sim), console)
    memory: dict[int, float] = {}
    start = time.perf_counter()
    controller.start()
    try:
        for mark in sorted({args.early, args.steps}):
            with seen:
                seen.wait_for(lambda: len(committed) >= mark or -1 in committed, timeout=3600)
            if -1 in committed:
                raise SystemExit("a step faulted: nothing to measure")
            time.sleep(1.0)  # the console has drawn the step
            gc.collect()
            memory[mark] = resident_mb()
            print(f"after {mark:>4} steps ({time.perf_counter() - start:6.0f} s): resident {memory[mark]:7.1f} MB",
                  flush=True)
    finally:
        controller.close()
        console.stop()
        loop.events.close()
    n = len(sim.query_points)
    growth = memory[args.steps] - memory[args.early]
    print(f"{'control, every record held' if args.keep_records else 'console'}: {args.scene}: N = {n} query points, one step's Sigma_f {n * n * 8 / 1e6:.1f} MB; "
          f"growth from step {args.early} to {args.steps}: {growth:+.1f} MB "
          f"({growth / (args.steps - args.early):+.3f} MB per step); target within 50 MB: "
          f"{'met' if abs(growth) <= 50 else 'NOT met'}")


if __name__ == "__main__":
    main()
