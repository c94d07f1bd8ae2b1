"""The loop thread and the loop's port: :class:`LoopRunner` runs a :class:`DissectionLoop` on its own thread
(``dissection-loop``) and is the :class:`~bro_console.loop.port.LoopPort` a front end uses: a command comes in
through :meth:`LoopRunner.send` (what it means is :func:`~bro_console.loop.command_meaning.to_loop`; a
decision is offered to its gate with :data:`~bro_console.loop.engine.DECISION_TIMEOUT_S`, Reset stop waits
as long for its answer, anything else is queued).

The runner thread runs steps; after a fault it holds (paused) until Resume, after an emergency stop until
Reset stop and Resume (the interrupted step then runs again from its start); it ends when the dissection
is over or the runner is closed. A simulated retraction's load steps are published as
:class:`~bro_console.loop.events.MotionFramed` events, drawn here (the arm's meshes) so that a front end
needs no robot or simulator code.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import TimeoutError as FutureTimeout

import numpy as np

from bro_console.loop.array_types import Floats
from bro_console.camera.frames import CameraIntrinsics, RGBDFrame
from bro_console.camera.observed_world import ObservedWorld
from bro_console.core.retraction import RetractionPlane
from bro_console.loop.arm_drawing import ArmLinkMesh, arm_link_meshes, motion_picture
from bro_console.loop.command_meaning import Accepted, Outcome, Refusal, to_loop
from bro_console.loop.commands import EmergencyStop, OperatorCommand, ResetStop
from bro_console.loop.engine import DECISION_TIMEOUT_S, DissectionLoop
from bro_console.loop.events import LoopEvent, MotionFramed
from bro_console.loop.gates import OnScreen
from bro_console.loop.port import PortSession, SceneSurface
from bro_console.loop.scene_surface import ObservedSurface, SimulatedSurface
from bro_console.loop.shared_state import Decide, LoopSnapshot
from bro_console.records import StepRecord, StepStore
from bro_console.registration.calibration import Registration
from bro_console.registration.session_check import StartCheck, start_check, tool_tip_pixel
from bro_console.robot.arm_mesh import ArmMesh
from bro_console.robot.driver import MotionFrame, SimulatedBackend
from bro_console.robot.sim_driver import SimDriver
from bro_console.robot.status import ArmReadout, read_arm
from bro_console.robot.trajectory import default_grasp_point
from bro_console.sim.dissection import SimulatedDissection

LOG = logging.getLogger(__name__)


class LoopRunner:
    """Run ``loop`` on a thread of its own and serve it through the loop port.

    Args:
        loop: the dissection loop.
        store: the session store the loop records into (older steps are read from it), or None.
        world: the scene around the map: a simulated one, or the surface as the camera saw it (default:
            the driver's world when it is a simulated backend).
        arm: the arm model drawn at the driver's joint state (default: a :class:`SimDriver`'s own, else
            the generated PSM model).
        registration: the camera-arm registration in use on a dVRK, or None.
        check_registration: at start, re-detect the tool-tip marker where the arm stands and warn when it
            is more than 3 mm from the registration's prediction (a real dVRK at its home pose).
    """

    def __init__(self, loop: DissectionLoop, store: StepStore | None = None,
                 world: SimulatedDissection | ObservedWorld | None = None, arm: ArmMesh | None = None,
                 registration: Registration | None = None, check_registration: bool = False) -> None:
        self._loop = loop
        self._store = store
        driver = loop.driver
        if world is None and isinstance(driver, SimulatedBackend):
            world = driver.world
        if world is None:
            raise ValueError("the console needs a tissue surface: a simulated scene or an observed one")
        self._scene: SceneSurface = (SimulatedSurface(world) if isinstance(world, SimulatedDissection)
                                     else ObservedSurface(world, lambda: loop.last_record))
        self._arm = arm if arm is not None else driver.arm if isinstance(driver, SimDriver) else ArmMesh()
        self._registration = registration
        self._check_registration = check_registration
        self._start_check: StartCheck | None = None
        q = loop.query_points
        self._session = PortSession(
            query_points=q, session_id=loop.session_id, max_steps=loop.settings.max_steps,
            prior_mean=loop.sbhm.predict_mean(q), prior_std=loop.sbhm.predict_std(q),
            first_retraction=loop.next_retraction if loop.last_record is None else None,
            simulated=isinstance(world, SimulatedDissection),
            tissue_centre=np.asarray(loop.tissue_centre, dtype=np.float64), exposure=loop.settings.exposure)
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ the port
    @property
    def session(self) -> PortSession:
        return self._session

    @property
    def scene(self) -> SceneSurface:
        return self._scene

    @property
    def registration(self) -> Registration | None:
        return self._registration

    @property
    def start_check(self) -> StartCheck | None:
        return self._start_check

    def snapshot(self) -> LoopSnapshot:
        return self._loop.snapshot()

    def last_record(self) -> StepRecord | None:
        return self._loop.last_record

    def stored_step(self, index: int) -> StepRecord | None:
        last = self._loop.last_record
        if last is not None and last.index == index:
            return last
        if self._store is None or self._loop.session_id is None:
            return None
        try:
            return self._store.step(self._loop.session_id, index)
        except LookupError:
            return None

    def subscribe(self, callback: Callable[[LoopEvent], None]) -> Callable[[], None]:
        return self._loop.subscribe(callback)

    def send(self, command: OperatorCommand, on_screen: OnScreen | None = None) -> Outcome:
        if isinstance(command, EmergencyStop):
            self.emergency_stop()  # never queued
            return Accepted()
        meant = to_loop(command, self._loop.snapshot(), on_screen)
        if meant is None:
            return Accepted()  # nothing for the loop (an inspect click, step-through)
        if isinstance(meant, Refusal):
            return meant
        if isinstance(meant, Decide):
            result = self._loop.submit(meant.decision, DECISION_TIMEOUT_S)
            return Accepted() if result.accepted else Refusal(result.reason)
        future = self._loop.put(meant)
        if not isinstance(meant, ResetStop):
            return Accepted()  # applied by the loop thread at its next stage boundary
        try:  # the arm lets go before the answer: wait for it, like a decision
            answer = future.result(timeout=DECISION_TIMEOUT_S)
        except FutureTimeout:
            if future.cancel():
                return Refusal(f"the loop did not take Reset stop within {DECISION_TIMEOUT_S:g} s")
            answer = future.result()
        return Accepted() if answer.accepted else Refusal(answer.reason)

    def emergency_stop(self) -> None:
        self._loop.emergency_stop()

    def arm_links(self) -> tuple[ArmLinkMesh, ...]:
        try:
            state = self._loop.driver.joint_state()
        except Exception:  # no reading from the arm right now: draw none rather than a stale one
            return ()
        return arm_link_meshes(self._arm, state.positions, state.jaw_rad)

    def arm_readout(self, fault: str | None) -> ArmReadout:
        return read_arm(self._loop.driver, self._loop.kinematics, fault)

    def tool_tip_pixel(self, intrinsics: CameraIntrinsics) -> tuple[float, float] | None:
        return tool_tip_pixel(self._registration, self._loop.driver, intrinsics)

    def first_frame(self) -> RGBDFrame | None:
        # A simulated camera renders without side effects; a real or recorded one is read by the loop alone.
        return self._loop.driver.observe() if isinstance(self._loop.driver, SimulatedBackend) else None

    def grasp_preview(self, tissue_vertices: Floats, plane: tuple[float, float, float]) -> Floats | None:
        """Where the arm will grasp for ``plane``: the far edge of the lifted side on the tissue surface (the
        trajectory stage applies the same rule to the cloud it sees at approval), or None (nothing lifted)."""
        a, b, c = plane
        try:
            return default_grasp_point(tissue_vertices, RetractionPlane((a, b), c))
        except ValueError:
            return None

    def follows_arm(self) -> bool:
        """Whether a front end should redraw the arm while the loop retracts (a real or emulated arm moves
        between events; a simulated one comes as motion frames)."""
        return not isinstance(self._loop.driver, SimulatedBackend)

    def on_motion_frame(self, frame: MotionFrame) -> None:
        """The solver settled a load step (its thread): publish it as drawn."""
        self._loop.events.publish(MotionFramed(self._loop.step_index, motion_picture(self._arm, frame)))

    # ------------------------------------------------------------------ the runner thread
    def start(self) -> None:
        """Check the registration (if asked) and run the loop in the ``dissection-loop`` thread."""
        if self._registration is not None and self._check_registration:
            self._start_check = start_check(self._registration, self._loop.driver)
            if self._start_check.warning is not None:
                LOG.warning("%s", self._start_check.warning)
        if isinstance(self._loop.driver, SimulatedBackend):
            self._loop.driver.stream_motion(self.on_motion_frame)
        self._thread = threading.Thread(target=self._run, name="dissection-loop", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        loop = self._loop
        while not self._closed.is_set() and not loop.finished:
            if loop.emergency_stopped:
                self._hold_until_resumed()
                continue
            outcome = loop.step()
            if outcome.record is None and not loop.finished and not loop.emergency_stopped:
                self._hold_until_resumed()  # a fault or a refused observation: nothing was committed

    def _hold_until_resumed(self) -> None:
        while not self._closed.is_set() and not self._loop.hold(timeout_s=0.5):
            pass

    def join(self, timeout_s: float | None = None) -> None:
        """Wait for the loop thread to end."""
        if self._thread is not None:
            self._thread.join(timeout_s)

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the loop and end its thread: an unfinished loop is emergency-stopped (the driver halts at
        once, the interrupted step commits nothing). TimeoutError when the thread outlives ``timeout_s``."""
        if not self._loop.finished and not self._loop.emergency_stopped:
            self._loop.emergency_stop()
        self._closed.set()
        if isinstance(self._loop.driver, SimulatedBackend):
            self._loop.driver.stream_motion(None)
        deadline = time.monotonic() + timeout_s
        if self._thread is not None:
            self._thread.join(max(0.0, deadline - time.monotonic()))
            if self._thread.is_alive():
                raise TimeoutError(f"the dissection-loop thread is still running after {timeout_s:.0f} s")
