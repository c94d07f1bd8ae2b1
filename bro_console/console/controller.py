"""Connect the operator console to a dissection loop: loop events -> views, operator commands -> decisions.

Threads: the loop runs in its own thread (``dissection-loop``), the only one that changes the loop; the
console's callbacks run on viser's worker threads and only put commands into the loop's queue
(:mod:`bro_console.loop.shared_state`) and read its snapshots: a decision is validated by the loop thread
and a refusal's reason goes back to the tab that sent it; nothing reaches the robot until the loop thread
accepts an approval. The emergency stop is handled directly in the callback, never queued. Loop events
arrive on the event bus's thread and only mark the view dirty; the ``console-refresh`` thread redraws
(and keeps the progress line, the camera image and the arm panel current); the ``console-animation``
thread draws a simulated retraction's load steps as the solver settles them. The controller's own shared
fields (the fault text, the records seen, the decision-time map) are touched under its lock only.

Step-through: ``ShowStep`` shows a stored step (from the session store, or the loop's own records when
there is no store) to the tab that asked, without re-running anything; other tabs stay live.

Decision-time map: at the incision gate the heat map is this step's posterior (the loop's "posterior"
event, after the update with this step's observation), and the cloud is this step's.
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
from bro_console.console.live_feeds import CameraFeed, ProgressFeed
from bro_console.console.registration_view import StartCheck, registration_markdown, start_check, tool_tip_pixel
from bro_console.camera.frames import CameraPose
from bro_console.console.view_state import (ACQUISITION, OCCLUSION, POSTERIOR_MEAN, POSTERIOR_STD, ArmLinkMesh,
                                            ConsoleView)
from bro_console.camera.observed_world import ObservedWorld
from bro_console.loop.engine import DECISION_TIMEOUT_S, DissectionLoop
from bro_console.loop.events import LoopEvent
from bro_console.loop.gates import CutRequest, Decision, IncisionProposal, RetractionProposal
from bro_console.loop.shared_state import LoopSnapshot, ResetStop
from bro_console.records import StepRecord
from bro_console.registration.calibration import Registration
from bro_console.robot.arm_mesh import ArmMesh
from bro_console.core.retraction import RetractionPlane
from bro_console.robot.driver import MotionFrame, SimulatedBackend
from bro_console.robot.sim_driver import SimDriver
from bro_console.robot.status import read_arm
from bro_console.robot.trajectory import default_grasp_point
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
        registration: the camera-arm registration in use on a dVRK (its residuals are shown, and the tool
            tip it predicts is drawn on the camera image), or None.
        check_registration: at start, re-detect the tool-tip marker where the arm stands and warn when it
            is more than 3 mm from the registration's prediction (a real dVRK at its home pose).
    """

    def __init__(self, loop: DissectionLoop, console: Console, store: Any | None = None,
                 world: SimulatedDissection | ObservedWorld | None = None, arm: ArmMesh | None = None,
                 registration: Registration | None = None,
                 check_registration: bool = False) -> None:
        self.loop = loop
        self.registration = registration
        self._check_registration = check_registration
        self.start_check: StartCheck | None = None
        self.console = console
        self.store = store
        if world is None and isinstance(loop.driver, SimulatedBackend):
            world = loop.driver.world
        self.world = world
        if arm is None:
            arm = loop.driver.arm if isinstance(loop.driver, SimDriver) else ArmMesh()
        self.arm = arm
        self._lock = threading.RLock()
        self._records: dict[int, StepRecord] = {}
        self._fault: str | None = None
        self._decision_map: tuple[int, dict[str, np.ndarray], np.ndarray] | None = None  # (step, layers, cloud)
        self._observed_cloud: np.ndarray | None = None
        self._thread: threading.Thread | None = None
        self._helpers: tuple[threading.Thread, ...] = ()
        self._dirty = threading.Event()
        self._closed = threading.Event()
        self._motions: queue.Queue[MotionFrame] = queue.Queue(maxsize=1)
        self.progress = ProgressFeed()
        self.camera_feed = CameraFeed()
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
        sbhm = self.loop.sbhm
        layers = {POSTERIOR_MEAN: sbhm.predict_mean(q), POSTERIOR_STD: sbhm.predict_std(q),
                  ACQUISITION: np.zeros(len(q))}  # exact moments: no Monte-Carlo texture on a blank map
        return ConsoleView(step=0, tissue_vertices=vertices, tissue_faces=faces, query_points=q, layers=layers,
                           arm_links=self._arm(), camera=self._camera, status=status, mode=self.loop.mode,
                           acquisition_function=self.loop.acquisition, prior=True)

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
            view = replace(self._at_decision_time(view, step), incision_candidates=proposal.indices,
                           pending_gate="incision")
        elif isinstance(proposal, CutRequest):  # the operator cuts by hand and confirms at the cut gate
            view = replace(self._at_decision_time(view, step), incision_candidates=proposal.indices,
                           pending_gate="cut")
        elif last is None and self.loop.next_retraction is not None:
            p = self.loop.next_retraction
            view = replace(view, acquisition_index=p.q_star_index, retraction_plane=p.plane.as_tuple(),
                           lifted_mask=p.lifted_mask)
        if snap.executing is not None:  # from approval to release (incision gate included): the executed plan
            view = replace(view, acquisition_index=snap.executing.q_star_index, executing=proposal is None,
                           retraction_plane=snap.executing.plane.as_tuple(), lifted_mask=snap.executing.lifted_mask)
            if proposal is None:
                view = replace(view, incision_candidates=np.zeros(0, np.int64))
        return self._with_grasp(view)

    def _at_decision_time(self, view: ConsoleView, step: int) -> ConsoleView:
        """``view`` with this step's posterior and cloud, once the loop has updated the map with them."""
        with self._lock:
            fresh = self._decision_map
        if fresh is None or fresh[0] != step:
            return view
        _, layers, cloud = fresh
        # This step's posterior is no record's yet: its metrics come with the record, at the commit.
        return replace(view, layers={**view.layers, **layers}, cloud_points=cloud, cloud_colors=None, prior=False,
                       metrics_step=None, auprc=None, discs_left=None)

    def _with_grasp(self, view: ConsoleView) -> ConsoleView:
        """Add where the arm will grasp for the retraction shown: the far edge of the lifted side on the
        tissue surface (the trajectory stage applies the same rule to the cloud it sees at approval)."""
        if view.retraction_plane is None or view.pending_gate != "retraction":
            return view  # once approved, the arm has grasped: the preview is over
        a, b, c = view.retraction_plane
        try:
            grasp = default_grasp_point(view.tissue_vertices, RetractionPlane((a, b), c))
        except ValueError:  # the plane lifts no tissue: no grasp to show
            return view
        return replace(view, grasp_point=grasp)

    def _status(self, snap: LoopSnapshot) -> str:
        warning = None if self.start_check is None else self.start_check.warning
        status = self._run_status(snap)
        return status if warning is None else f"**{warning}**  \n{status}"

    def _run_status(self, snap: LoopSnapshot) -> str:
        step = snap.step_index
        if isinstance(snap.proposal, CutRequest) and not snap.emergency_stopped:
            return (f"step {step}: cut at the {len(snap.proposal.indices)} pink points by hand, then Approve "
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
        """Redraw the live view for every browser (a tab looking at a stored step keeps it) and the panels."""
        with self._lock:
            try:
                self.console.show(self.live_view())
                self.refresh_panels()
            except Exception:  # drawing must never take the loop down
                LOG.exception("console refresh failed")

    def refresh_panels(self) -> None:
        """The progress line, the camera image (when a new frame or proposal came) and the arm panel."""
        stage = self.progress.current()
        if stage is None:
            self.console.status.show_progress(None, 0.0)
        else:
            self.console.status.show_progress(stage.label, stage.elapsed_s(), stage.fraction)
        picture = self.camera_feed.image_if_changed(
            self.console.view, lambda k: tool_tip_pixel(self.registration, self.loop.driver, k))
        if picture is not None:
            self.console.camera.show(*picture)
        self.console.arm.show(read_arm(self.loop.driver, self.loop.kinematics, self.fault))

    def _refresher(self) -> None:
        # Events only mark the view dirty; this thread draws the newest state, so a burst of events
        # costs one redraw, not a backlog that lags behind the loop. Between events it keeps the
        # progress line and the arm panel live (5 Hz) and follows a real (or emulated) arm as it moves.
        while not self._closed.is_set():
            if self._dirty.wait(timeout=0.2):
                self._dirty.clear()
                self.refresh()
                continue
            try:
                if self.loop.state == "retracting" and not isinstance(self.loop.driver, SimulatedBackend):
                    self._move_arm()
                self.refresh_panels()
            except Exception:
                LOG.exception("console panel refresh failed")

    def _move_arm(self) -> None:
        view = self.console.view
        if view is None:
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
                if isinstance(self.world, ObservedWorld):  # not simulated: show what the camera saw
                    self.world.update(record.cloud)
            elif event.kind == "posterior":
                visible = np.asarray(event.data["visible"], dtype=bool)
                layers = {POSTERIOR_MEAN: np.asarray(event.data["mu"]),
                          POSTERIOR_STD: np.sqrt(np.maximum(np.asarray(event.data["cov_diag"]), 0.0)),
                          OCCLUSION: (~visible).astype(np.float64)}
                cloud = self._observed_cloud
                self._decision_map = (event.step, layers, cloud) if cloud is not None else None
            elif event.kind == "observation":
                self._observed_cloud = np.asarray(event.data["cloud"])
        if event.kind == "observation":
            self.camera_feed.on_frame(event.data["frame"])
        if event.kind == "state":
            self.progress.on_state(str(event.data.get("state")))
        if event.kind in ("step", "proposal", "state", "fault", "finished", "observation"):
            self._dirty.set()

    def refresh_soon(self) -> None:
        """Ask for a redraw from any thread (e.g. when the driver hands an incision to the operator)."""
        self._dirty.set()

    def _on_motion_frame(self, frame: MotionFrame) -> None:
        """A load step settled (the solver's thread): hand the newest to the animation thread."""
        self.progress.on_load_step(frame.index, frame.count)
        try:
            self._motions.get_nowait()  # a newer frame replaces one not drawn yet
        except queue.Empty:
            pass
        self._motions.put_nowait(frame)

    def _animator(self) -> None:
        """Draw each load step of a simulated retraction as the solver settles it, the arm following the
        carry waypoints: the tissue moves while the solve goes on."""
        while not self._closed.is_set():
            try:
                frame = self._motions.get(timeout=0.2)
            except queue.Empty:
                continue
            arm = None if frame.arm_joints is None else arm_link_meshes(self.arm, frame.arm_joints, frame.jaw_rad)
            try:
                self.console.animate(frame.tissue, arm_links=arm)
                self.refresh_panels()
            except ValueError:  # the view on screen is not this tissue
                pass
            except Exception:
                LOG.exception("console animation failed")

    # ------------------------------------------------------------------ commands
    def on_command(self, command: oc.OperatorCommand) -> None:
        """Handle one operator command (called on a viser worker thread)."""
        operator = command.operator  # session and tab (operator_commands.OperatorCommand.operator)
        loop = self.loop
        if isinstance(command, oc.EmergencyStop):
            loop.emergency_stop()
            self.refresh()
            return
        if isinstance(command, (oc.Approve, oc.Skip, oc.Revert)):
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
        """Show the tab that asked a stored step (display only: nothing is re-run, other tabs stay live)."""
        if command.target_step >= self.loop.step_index:
            self.console.show_live(command.client_id)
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
        view = self._record_view(record, None, f"showing stored step {record.index} (nothing re-run); "
                                                f"step {self.loop.step_index} is live")
        # Only that step's state: its map and cloud, the tissue at rest (not the live, maybe lifted, one), no arm.
        if isinstance(self.world, SimulatedDissection):
            view = replace(view, tissue_vertices=np.asarray(self.world.mechanics.rest))
        self.console.show_stored(command.client_id, replace(view, arm_links=()))

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        """Check the registration (if asked), show the first view and run the loop in a background thread."""
        if self.registration is not None and self._check_registration:
            self.start_check = start_check(self.registration, self.loop.driver)
            if self.start_check.warning is not None:
                LOG.warning("%s", self.start_check.warning)
        self.console.arm.show_registration(registration_markdown(self.registration, self.start_check))
        if isinstance(self.loop.driver, SimulatedBackend):
            # A simulated camera renders without side effects: show the scene before the first step. (A
            # real or recorded camera is read by the loop alone; its first frame comes with the first step.)
            self.camera_feed.on_frame(self.loop.driver.observe())
        self.refresh()
        self._helpers = (threading.Thread(target=self._refresher, name="console-refresh", daemon=True),
                         threading.Thread(target=self._animator, name="console-animation", daemon=True))
        self._thread = threading.Thread(target=self._run, name="dissection-loop", daemon=True)
        if isinstance(self.loop.driver, SimulatedBackend):
            self.loop.driver.stream_motion(self._on_motion_frame)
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
        if isinstance(self.loop.driver, SimulatedBackend):
            self.loop.driver.stream_motion(None)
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
