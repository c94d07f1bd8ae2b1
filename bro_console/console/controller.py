"""Connect the operator console to a dissection loop: loop events -> views, operator commands -> decisions.

Threads: the loop runs in its own thread (``dissection-loop``), the only one that changes the loop; the
console's callbacks run on viser's worker threads and only put commands into the loop's queue
(:mod:`bro_console.loop.shared_state`) and read its snapshots: a decision is validated by the loop thread
and a refusal's reason goes back to the tab that sent it; nothing reaches the robot until the loop thread
accepts an approval. The emergency stop is handled directly in the callback, never queued. Loop events
arrive on the event bus's thread and only mark the view dirty; the ``console-refresh`` thread redraws;
the ``console-animation`` thread replays a retraction's frames on its own timer. The controller's own
shared fields (the fault text, the records seen, whether an operator is browsing) are touched under its
lock only.

Step-through: ``ShowStep`` shows a stored step (from the session store, or the loop's own records when
there is no store) without re-running anything; the next loop event brings the live view back.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np

from bro_console.console import operator_commands as oc
from bro_console.console.app import Console
from bro_console.console.from_record import view_from_record
from bro_console.camera.frames import CameraPose
from bro_console.console.view_state import ACQUISITION, POSTERIOR_MEAN, POSTERIOR_STD, ArmLinkMesh, ConsoleView
from bro_console.camera.observed_world import ObservedWorld
from bro_console.loop.engine import DECISION_TIMEOUT_S, DissectionLoop
from bro_console.loop.events import LoopEvent
from bro_console.loop.gates import Decision, IncisionProposal, RetractionProposal
from bro_console.loop.shared_state import LoopSnapshot, ResetStop
from bro_console.records import StepRecord
from bro_console.robot.arm_mesh import ArmMesh
from bro_console.robot.driver import RetractionMotion, SimulatedBackend
from bro_console.robot.sim_driver import SimDriver
from bro_console.sim.dissection import SimulatedDissection

LOG = logging.getLogger(__name__)


def arm_link_meshes(arm: ArmMesh, joints: np.ndarray, jaw_rad: float) -> tuple[ArmLinkMesh, ...]:
    """The arm's visual meshes at a joint state, one :class:`ArmLinkMesh` per geometry of the URDF scene.

    Args:
        arm: a :class:`bro_console.robot.arm_mesh.ArmMesh`.
        joints: (6,) joint vector, rad / m.  jaw_rad: jaw angle, rad.
    """
    arm.urdf.update_cfg(arm.configuration(joints, jaw_rad))
    scene = arm.urdf.scene
    links = []
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph.get(node)
        mesh = scene.geometry[geometry_name]
        links.append(ArmLinkMesh(name=str(node), vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces),
                                 link_to_scene=arm.scene_from_base @ transform))
    return tuple(links)


class ConsoleController:
    """Drive ``loop`` from ``console`` and keep the console's view in step with the loop.

    Args:
        loop: the dissection loop.
        console: the operator console.
        store: the session store the loop records into (for step-through), or None.
        world: the scene that supplies the tissue mesh and the camera: a simulated one, or the surface as
            the camera saw it (default: the driver's world when it is a simulated backend).
        arm: the arm model drawn at the driver's joint state (default: a :class:`SimDriver`'s own, else
            the generated PSM model).
        confirmation: the dVRK driver's incision hand-off; while it waits, Approve means "cut made"
            and Skip "not cut".
    """

    def __init__(self, loop: DissectionLoop, console: Console, store: Any | None = None,
                 world: SimulatedDissection | ObservedWorld | None = None, arm: ArmMesh | None = None,
                 confirmation: Any | None = None) -> None:
        self.loop = loop
        self.console = console
        self.store = store
        if world is None and isinstance(loop.driver, SimulatedBackend):
            world = loop.driver.world
        self.world = world
        if arm is None:
            arm = loop.driver.arm if isinstance(loop.driver, SimDriver) else ArmMesh()
        self.arm = arm
        self.confirmation = confirmation
        self._lock = threading.RLock()
        self._records: dict[int, StepRecord] = {}
        self._fault: str | None = None
        self._browsing = False  # an operator is looking at a stored step: live updates wait
        self._thread: threading.Thread | None = None
        self._helpers: tuple[threading.Thread, ...] = ()
        self._dirty = threading.Event()
        self._closed = threading.Event()
        self._motions: queue.Queue[RetractionMotion] = queue.Queue(maxsize=1)
        self._unsubscribe = loop.subscribe(self._on_event)
        self._camera = self._camera_pose()

    @property
    def fault(self) -> str | None:
        """Why the last step was not completed (None once the loop moves on)."""
        with self._lock:
            return self._fault

    @property
    def records(self) -> dict[int, StepRecord]:
        """A copy of the step records this controller has seen, by index."""
        with self._lock:
            return dict(self._records)

    # ------------------------------------------------------------------ geometry of the scene
    def _camera_pose(self) -> CameraPose | None:
        if self.world is None:
            return None
        camera = self.world.camera
        return CameraPose(camera.intrinsics, camera.camera_to_scene)

    def _tissue(self) -> tuple[np.ndarray, np.ndarray]:
        if self.world is None:
            raise ValueError("the console needs a tissue surface: a simulated scene or an observed one")
        vertices, faces = self.world.surface()
        return np.asarray(vertices), np.asarray(faces)

    def _arm(self) -> tuple[ArmLinkMesh, ...]:
        try:
            state = self.loop.driver.joint_state()
        except Exception:  # no reading from the arm right now: draw none rather than a stale one
            return ()
        return arm_link_meshes(self.arm, state.positions, state.jaw_rad)

    def _cut_discs(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        sim = self.world
        if not isinstance(sim, SimulatedDissection):  # an observed world has no known discs
            return None, None
        cut = sim.cut_discs()
        return sim.disc_geometry(cut) if cut else (None, None)

    # ------------------------------------------------------------------ views
    def _record_view(self, record: StepRecord, pending_gate: str | None, status: str) -> ConsoleView:
        vertices, faces = self._tissue()
        centres, radii = self._cut_discs()
        return view_from_record(
            record, query_points=self.loop.query_points, tissue_vertices=vertices, tissue_faces=faces,
            acquisition=record.acquisition or self.loop.acquisition, ground_truth=record.truth, pending_gate=pending_gate,
            latest_step=max(self.loop.step_index, record.index), cut_disc_centres=centres,
            cut_disc_radii=radii, arm_links=self._arm(), camera=self._camera, status=status)

    def _prior_view(self, status: str) -> ConsoleView:
        """The view before the first step: the prior map and the initial proposal."""
        vertices, faces = self._tissue()
        q = self.loop.query_points
        mu, cov = self.loop.sbhm.predict(q, n_samples=100, rng=np.random.default_rng(0))
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        return ConsoleView(step=0, tissue_vertices=vertices, tissue_faces=faces, query_points=q,
                           layers={POSTERIOR_MEAN: mu, POSTERIOR_STD: std, ACQUISITION: np.zeros(len(q))},
                           arm_links=self._arm(), camera=self._camera, status=status, mode=self.loop.mode,
                           acquisition_function=self.loop.acquisition)

    def live_view(self) -> ConsoleView:
        """What the loop is doing now: the last step's map with the pending proposal, if any."""
        snap = self.loop.snapshot()
        gate, proposal, step = snap.gate, snap.proposal, snap.step_index
        status = self._status(snap)
        last = self.loop.last_record
        view = self._record_view(last, gate, status) if last is not None else self._prior_view(status)
        # The live step is the one in progress: its map is the last committed step's posterior.
        view = replace(view, step=step, latest_step=step, mode=snap.mode, acquisition_function=snap.acquisition,
                       paused=snap.paused, emergency_stopped=snap.emergency_stopped, finished=snap.finished,
                       proposal_id=None if snap.gate is None else (snap.gate_id, snap.revision),
                       overridden=snap.gate is not None and snap.proposal is not snap.planned)
        if isinstance(proposal, RetractionProposal):
            view = replace(view, acquisition_index=proposal.q_star_index, retraction_plane=proposal.plane.as_tuple(),
                           lifted_mask=proposal.lifted_mask, pending_gate="retraction")
        elif isinstance(proposal, IncisionProposal):
            view = replace(view, incision_candidates=proposal.indices, pending_gate="incision")
        elif (requested := self._cut_requested()) is not None:
            view = replace(view, incision_candidates=requested, pending_gate="incision")
        elif last is None and self.loop.next_retraction is not None:
            p = self.loop.next_retraction
            view = replace(view, acquisition_index=p.q_star_index, retraction_plane=p.plane.as_tuple(),
                           lifted_mask=p.lifted_mask)
        if snap.executing is not None:  # from approval to release (incision gate included): the executed plan
            view = replace(view, acquisition_index=snap.executing.q_star_index, executing=proposal is None,
                           retraction_plane=snap.executing.plane.as_tuple(), lifted_mask=snap.executing.lifted_mask)
            if proposal is None:
                view = replace(view, incision_candidates=np.zeros(0, np.int64))
        return view

    def _cut_requested(self) -> np.ndarray | None:
        """Query-point indices of an incision the driver handed to the operator, or None."""
        points = None if self.confirmation is None else self.confirmation.pending
        if points is None:
            return None
        q = self.loop.query_points
        return np.unique(np.argmin(np.linalg.norm(q[None, :, :2] - points[:, None, :2], axis=2), axis=1))

    def _status(self, snap: LoopSnapshot) -> str:
        step, requested = snap.step_index, self._cut_requested()
        if requested is not None:
            return (f"step {step}: cut at the {len(requested)} pink points, then Approve "
                    "(Skip if they were not cut)")
        if snap.emergency_stopped:
            return f"step {step}: EMERGENCY STOP - the arm is halted"
        if snap.finished:
            return self._summary(step)
        if snap.gate is not None:
            return f"step {step}: {snap.gate} proposed, waiting for the operator's approval"
        fault = self.fault
        if fault is not None:
            return f"step {step}: not completed ({fault}); nothing was recorded. Resume to try again"
        if snap.paused:
            return f"step {step}: paused"
        return f"step {step}: {snap.state}"

    def _summary(self, steps: int) -> str:
        """What the dissection achieved, for the end of the run."""
        last = self.loop.last_record
        left = None if last is None else last.metrics.discs_left
        cut = None if not isinstance(self.world, SimulatedDissection) else len(self.world.cut_discs())
        if left == 0:
            why = "every attachment disc was cut"
        elif self.loop.settings.max_steps <= steps:
            why = f"the {self.loop.settings.max_steps}-step limit was reached"
        else:
            why = "the operator stopped the session"
        discs = "" if left is None else f"; discs cut {cut}, still attached {left}"
        return f"finished after {steps} steps ({why}){discs}"

    def refresh(self) -> None:
        """Redraw the live view for every browser (unless someone is stepping through stored steps)."""
        with self._lock:
            if self._browsing:
                return
            try:
                self.console.show(self.live_view())
            except Exception:  # drawing must never take the loop down
                LOG.exception("console refresh failed")

    def _refresher(self) -> None:
        # Events only mark the view dirty; this thread draws the newest state, so a burst of events
        # costs one redraw, not a backlog that lags behind the loop.
        while not self._closed.is_set():
            if self._dirty.wait(timeout=0.2):
                self._dirty.clear()
                self.refresh()
            elif self.loop.state == "retracting" and not isinstance(self.loop.driver, SimulatedBackend):
                self._move_arm()  # a real (or emulated) arm: follow its measured joints while it moves

    def _move_arm(self) -> None:
        view = self.console.view
        if view is None or self._browsing:
            return
        try:
            self.console.animate(view.tissue_vertices, arm_links=self._arm())
        except ValueError:
            pass

    def _on_event(self, event: LoopEvent) -> None:
        with self._lock:
            if event.kind == "fault":
                self._fault = str(event.data.get("reason"))
            elif event.kind in ("step", "proposal"):
                self._fault = None
            if event.kind == "step":
                record = event.data["record"]
                self._records[record.index] = record
                self._browsing = False  # the loop moved on: show it
                if isinstance(self.world, ObservedWorld):  # not simulated: show what the camera saw
                    self.world.update(record.cloud)
            browsing = self._browsing
        if event.kind == "state" and event.data.get("state") == "observing" and not browsing:
            self._queue_animation()
        if event.kind in ("step", "proposal", "state", "fault", "finished"):
            self._dirty.set()

    def refresh_soon(self) -> None:
        """Ask for a redraw from any thread (e.g. when the driver hands an incision to the operator)."""
        self._dirty.set()

    def _queue_animation(self) -> None:
        """Hand the retraction that just finished (simulation only) to the animation thread; a newer one
        replaces one still waiting."""
        motion = self.loop.driver.last_motion() if isinstance(self.loop.driver, SimulatedBackend) else None
        if motion is None:
            return
        try:
            self._motions.get_nowait()
        except queue.Empty:
            pass
        self._motions.put_nowait(motion)

    def _animator(self, frame_s: float = 0.08) -> None:
        """Play each queued retraction's load steps, the arm following the carry waypoints.

        The quasi-static solve returns all its load-step states at once, so the tissue is animated from
        rest to the held shape right after the solve rather than while it runs.
        """
        while not self._closed.is_set():
            try:
                motion = self._motions.get(timeout=0.2)
            except queue.Empty:
                continue
            for frame, joints in zip(motion.tissue_frames, motion.arm_joints):
                if self._closed.is_set() or self._motions.qsize():
                    break
                arm = None if joints is None else arm_link_meshes(self.arm, joints, motion.jaw_rad)
                try:
                    self.console.animate(frame, arm_links=arm)
                except ValueError:  # the view on screen is not this tissue (e.g. a stored step)
                    break
                self._closed.wait(frame_s)

    # ------------------------------------------------------------------ commands
    def on_command(self, command: oc.OperatorCommand) -> None:
        """Handle one operator command (called on a viser worker thread)."""
        operator = command.operator  # session and tab (operator_commands.OperatorCommand.operator)
        loop = self.loop
        if isinstance(command, oc.EmergencyStop):
            loop.emergency_stop()
            self.refresh()
            return
        if isinstance(command, (oc.Approve, oc.Skip)) and self.confirmation is not None and self._cut_requested() is not None:
            if isinstance(command, oc.Approve):
                self.confirmation.confirm(f"cut confirmed in the console by {operator}")
            else:
                self.confirmation.reject(f"not cut ({operator})")
        elif isinstance(command, (oc.Approve, oc.Skip, oc.Revert)):
            kind = {oc.Approve: "approve", oc.Skip: "skip", oc.Revert: "revert"}[type(command)]
            self._submit(command, _decision(command.gate, kind, operator, command.proposal_id))
        elif isinstance(command, oc.AdjustPlane):
            plane = (float(np.cos(command.angle_rad)), float(np.sin(command.angle_rad)), float(command.offset_m))
            self._submit(command, _decision("retraction", "override", operator, command.proposal_id, plane=plane))
        elif isinstance(command, oc.ResetStop):
            result = loop.put(ResetStop()).result(timeout=DECISION_TIMEOUT_S)
            if not result.accepted:
                self.console.refuse(command, result.reason)
        elif isinstance(command, oc.PickQueryPoint):
            self._pick(command, operator)
        elif isinstance(command, oc.Pause):
            loop.pause()
        elif isinstance(command, oc.Resume):
            loop.resume()
        elif isinstance(command, oc.Stop):
            gate, _ = loop.pending()
            if gate is None:
                self.console.refuse(command, "stop takes effect at a gate: wait for the next proposal")
            else:
                self._submit(command, Decision(gate, "stop", operator))
        elif isinstance(command, oc.SetMode):
            loop.set_mode(command.mode)
        elif isinstance(command, oc.SetAcquisition):
            try:
                loop.set_acquisition(command.name)  # queued: applied by the loop thread at its next stage boundary
            except ValueError as error:
                self.console.refuse(command, str(error))
        elif isinstance(command, oc.ShowStep):
            self._show_step(command)
            return
        self.refresh()

    def _submit(self, command: oc.OperatorCommand, decision: Decision) -> None:
        snap = self.loop.snapshot()
        if command.step != snap.step_index and snap.gate is not None:
            self.console.refuse(command, f"that was step {command.step}; step {snap.step_index} is pending now")
            return
        result = self.loop.submit(decision)
        if not result.accepted:
            self.console.refuse(command, result.reason)

    def _pick(self, command: oc.PickQueryPoint, operator: str) -> None:
        gate, proposal = self.loop.pending()
        if not command.edit or command.gate is None or gate is None:
            return  # inspection only: a click changes nothing unless the operator chose an edit mode
        if command.gate == "retraction":
            self._submit(command, _decision("retraction", "override", operator, command.proposal_id,
                                            q_star_index=int(command.index)))
        elif isinstance(proposal, IncisionProposal):
            chosen = set(int(i) for i in proposal.indices)
            chosen ^= {int(command.index)}
            self._submit(command, _decision("incision", "override", operator, command.proposal_id,
                                            incision_indices=tuple(sorted(chosen))))

    def _show_step(self, command: oc.ShowStep) -> None:
        if command.target_step == self.loop.step_index:
            with self._lock:
                self._browsing = False
            self.refresh()  # back to the live step
            return
        record = self.records.get(command.target_step)
        if record is None and self.store is not None and self.loop.session_id is not None:
            try:
                record = self.store.step(self.loop.session_id, command.target_step)
            except LookupError:
                record = None
        if record is None:
            self.console.refuse(command, f"there is no stored step {command.target_step}")
            return
        with self._lock:
            self._browsing = True
            self.console.show(self._record_view(record, None, f"showing stored step {record.index} (nothing re-run); "
                                                f"step {self.loop.step_index} is live"))

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        """Show the first view and run the loop in a background thread."""
        self.refresh()
        self._helpers = (threading.Thread(target=self._refresher, name="console-refresh", daemon=True),
                         threading.Thread(target=self._animator, name="console-animation", daemon=True))
        self._thread = threading.Thread(target=self._run, name="dissection-loop", daemon=True)
        for thread in (*self._helpers, self._thread):
            thread.start()

    def _run(self) -> None:
        """The loop thread: run steps; after a fault wait for Resume, after an E-STOP for Reset stop and
        Resume (the interrupted step then runs again from its start); end when the dissection is over."""
        while not self._closed.is_set() and not self.loop.finished:
            if self.loop.emergency_stopped:
                self._hold_until_resumed()
                continue
            outcome = self.loop.step()
            if outcome.record is None and not self.loop.finished and not self.loop.emergency_stopped:
                self.refresh_soon()  # a fault or a refused observation: nothing was committed
                self._hold_until_resumed()
        self.refresh_soon()

    def _hold_until_resumed(self) -> None:
        while not self._closed.is_set() and not self.loop.hold(timeout_s=0.5):
            pass

    def join(self, timeout_s: float | None = None) -> None:
        """Wait for the loop thread to end."""
        if self._thread is not None:
            self._thread.join(timeout_s)

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the loop and end the controller's threads.

        A console that goes away must not leave the arm moving or a gate waiting for nobody: an
        unfinished loop is emergency-stopped (the driver halts at once, the interrupted step commits
        nothing), then the loop, refresh and animation threads are joined. Raises ``TimeoutError``
        naming the threads still running after ``timeout_s``.
        """
        if not self.loop.finished and not self.loop.emergency_stopped:
            self.loop.emergency_stop()
        self._closed.set()
        self._unsubscribe()
        deadline = time.monotonic() + timeout_s
        threads = (*self._helpers, *(() if self._thread is None else (self._thread,)))
        for thread in threads:
            thread.join(max(0.0, deadline - time.monotonic()))
        alive = [t.name for t in threads if t.is_alive()]
        if alive:
            raise TimeoutError(f"console threads still running after {timeout_s:.0f} s: {', '.join(alive)}")


def _decision(gate: str, kind: str, operator: str, proposal_id: tuple[int, int] | None, **override: Any) -> Decision:
    """A Decision naming the proposal (gate id, revision) the operator's command was made on."""
    gate_id, revision = (None, None) if proposal_id is None else (int(proposal_id[0]), int(proposal_id[1]))
    return Decision(gate, kind, operator, gate_id=gate_id, revision=revision, **override)
