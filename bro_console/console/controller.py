"""Connect the operator console to a running loop through its port: loop events -> views, operator
commands -> the port.

The controller knows the loop only as a :class:`~bro_console.loop.port.LoopPort` (typed snapshot, typed
events, typed commands; :class:`~bro_console.loop.runner.LoopRunner` implements it and owns the loop
thread): it never touches the driver, the simulator or the loop's internals. What it shows is
:func:`~bro_console.console.compose.compose` of what the port says; an operator's command (the loop's own
vocabulary, :mod:`bro_console.loop.commands`) goes to :meth:`~bro_console.loop.port.LoopPort.send` with
what the sending tab showed, and a refusal's reason goes back to that tab.

Threads: the console's callbacks run on viser's worker threads and only send commands through the port
(into the loop's queue) and read snapshots: a decision is validated by the loop thread and a refusal's
reason goes back to the tab that sent it; nothing reaches the robot until the loop thread accepts an
approval. The emergency stop is handled directly in the callback, never queued. Loop events arrive on the event bus's thread and
only mark the view dirty; the ``console-refresh`` thread redraws (and keeps the progress line, the camera
image and the arm panel current); the ``console-animation`` thread draws a simulated retraction's load
steps (motion-frame events) as the solver settles them. The controller's own shared fields (the fault
text, this step's decision-time map) are touched under its lock only.

Step-through: ``ShowStep`` shows a stored step (read from the store on demand) to the tab that asked,
without re-running anything; other tabs stay live.

What a tab showed: every decision is stamped with :meth:`Console.on_screen` of the tab that sent it (the
live proposal its panel drew and for how long, or the stored step it shows), so the loop refuses, and
records, a decision from a stepped-back tab or one sent before the proposal was on screen long enough.

The camera panel shows the camera frame of the state now: a frame taken while the tissue was lifted is
replaced by a fresh one (a simulated camera renders freely) once the tissue is released or the arm has
stopped, when the loop waits (at a gate, paused, stopped or done) and the simulator is still.
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import replace

from bro_console.console.app import Console
from bro_console.console.compose import DecisionMap, Progress, Surroundings, compose, finish_reason, stored_view
from bro_console.console.live_feeds import CameraFeed, ProgressFeed
from bro_console.console.registration_view import registration_markdown
from bro_console.console.rules import STALL_STEPS
from bro_console.console.run_summary import run_summary, summary_file, summary_markdown
from bro_console.console.view_state import ConsoleView
from bro_console.loop import commands as oc
from bro_console.loop.arm_drawing import MotionPicture
from bro_console.loop.command_meaning import Refusal
from bro_console.loop.events import (Faulted, Finished, LoopEvent, MotionFramed, Observed, PosteriorReady,
                                     ProposalOpened, StateChanged, StepCommitted)
from bro_console.loop.port import LoopPort
from bro_console.records import StepRecord
from bro_console.store.session_store import step_json

LOG = logging.getLogger(__name__)


class ConsoleController:
    """Drive the loop behind ``port`` from ``console`` and keep the console's view in step with it.

    Args:
        port: the running loop (e.g. a :class:`~bro_console.loop.runner.LoopRunner`).
        console: the operator console.
        stall_steps: after this many steps in a row that cut nothing, the status says the dissection is not
            progressing and what the surgeon can do.
    """

    def __init__(self, port: LoopPort, console: Console, *, stall_steps: int = STALL_STEPS) -> None:
        if stall_steps < 1:
            raise ValueError(f"stall_steps must be >= 1, got {stall_steps}")
        self.port = port
        self.console = console
        self._lock = threading.RLock()
        self._progress = Progress(limit=stall_steps)
        self._stale_frame = False  # the camera frame shown was taken before the tissue was released
        self._fault: str | None = None
        self._observed: Observed | None = None
        self._decision_map: DecisionMap | None = None
        self._helpers: tuple[threading.Thread, ...] = ()
        self._dirty = threading.Event()
        self._closed = threading.Event()
        self._motions: queue.Queue[MotionPicture] = queue.Queue(maxsize=1)
        self.progress = ProgressFeed()
        self.camera_feed = CameraFeed()
        self._started_s = time.monotonic()
        self._summarized = False  # the end-of-run summary is shown (once)
        self._unsubscribe = port.subscribe(self._on_event)

    @property
    def fault(self) -> str | None:
        """Why the last step was not completed (None once the loop moves on)."""
        with self._lock:
            return self._fault

    # ------------------------------------------------------------------ views
    def _surroundings(self, *, at_rest: bool = False) -> Surroundings:
        scene = self.port.scene
        vertices, faces = scene.rest_surface() if at_rest else scene.surface()
        check = self.port.start_check
        return Surroundings(vertices, faces, scene.cut_discs(), () if at_rest else self.port.arm_links(),
                            scene.camera_pose, None if check is None else check.warning)

    def live_view(self) -> ConsoleView:
        """What the loop is doing now: the last step's map with the pending proposal, if any."""
        with self._lock:
            decision_map, fault, progress = self._decision_map, self._fault, self._progress
        view = compose(self.port.snapshot(), self.port.session, self.port.last_record(), decision_map,
                       self._surroundings(), fault, progress)
        if view.pending_gate == "retraction" and view.retraction_plane is not None:  # once approved, the arm
            view = replace(view, grasp_point=self.port.grasp_preview(view.tissue_vertices, view.retraction_plane))
        return view

    def refresh(self) -> None:
        """Redraw the live view for every browser (a tab looking at a stored step keeps it) and the panels."""
        with self._lock:
            try:
                view = self.live_view()
                self.console.show(view)
                if view.finished and not self._summarized:
                    self._summarized = True
                    self._show_summary()
                self.refresh_panels()
            except Exception:  # drawing must never take the loop down
                LOG.exception("console refresh failed")

    def _show_summary(self) -> None:
        """The end-of-run summary panel, from the stored steps (read one at a time), and its download."""
        snapshot, session = self.port.snapshot(), self.port.session
        steps: list[dict[str, object]] = []

        def records() -> Iterator[StepRecord]:
            for index in range(snapshot.step_index):
                record = self.port.stored_step(index)
                if record is not None:
                    steps.append(step_json(record))
                    yield record

        cut = self.port.scene.cut_discs()
        summary = run_summary(records(), why=finish_reason(snapshot.step_index, session, self.port.last_record()),
                              discs_cut=None if cut is None else len(cut[1]),
                              elapsed_s=time.monotonic() - self._started_s, session_id=session.session_id)
        self.console.show_summary(summary_markdown(summary), lambda: summary_file(summary, steps))

    def refresh_panels(self) -> None:
        """The progress line, the camera image (when a new frame or proposal came) and the arm panel."""
        stage = self.progress.current()
        if stage is None:
            self.console.status.show_progress(None, 0.0)
        else:
            self.console.status.show_progress(stage.label, stage.elapsed_s(), stage.fraction)
        self._renew_frame()
        self.camera_feed.draw_if_changed(self.console.view, self.port.tool_tip_pixel, self.console.camera.show)
        self.console.arm.show(self.port.arm_readout(self.fault))

    def _renew_frame(self) -> None:
        """Replace a camera frame taken before the tissue was released (or the arm stopped) by one of now,
        once the loop waits and the simulator is still (a real camera's frames are the loop's alone)."""
        with self._lock:
            if not self._stale_frame:
                return
        snapshot = self.port.snapshot()
        waiting = (snapshot.emergency_stopped or snapshot.finished or snapshot.paused
                   or (snapshot.gate is not None and snapshot.mode == "supervised"))
        if not waiting:
            return
        frame = self.port.first_frame()
        with self._lock:
            self._stale_frame = False
        if frame is not None:
            self.camera_feed.on_frame(frame)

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
                if self.port.snapshot().state == "retracting" and self.port.follows_arm():
                    self._move_arm()
                self.refresh_panels()
            except Exception:
                LOG.exception("console panel refresh failed")

    def _move_arm(self) -> None:
        view = self.console.view
        if view is None:
            return
        try:
            self.console.animate(view.tissue_vertices, arm_links=self.port.arm_links())
        except ValueError:
            pass

    def _on_event(self, event: LoopEvent) -> None:
        if isinstance(event, MotionFramed):
            self._on_motion(event.picture)
            return
        with self._lock:
            if isinstance(event, Faulted):
                self._fault = event.reason
            elif isinstance(event, (StepCommitted, ProposalOpened)):
                self._fault = None
            if isinstance(event, StepCommitted):
                self._progress = self._progress.after(event.record)
            if isinstance(event, (StepCommitted, Finished)) or (isinstance(event, StateChanged)
                                                                and event.state in ("stopped", "paused")):
                self._stale_frame = True
            if isinstance(event, Observed):
                self._observed = event
            elif isinstance(event, PosteriorReady) and self._observed is not None:
                self._decision_map = DecisionMap.of(event, self._observed)
        if isinstance(event, Observed):
            self.camera_feed.on_frame(event.frame)
        if isinstance(event, StateChanged):
            self.progress.on_state(event.state)
        if isinstance(event, (StepCommitted, ProposalOpened, StateChanged, Faulted, Finished, Observed)):
            self._dirty.set()

    def refresh_soon(self) -> None:
        """Ask for a redraw from any thread."""
        self._dirty.set()

    def _on_motion(self, picture: MotionPicture) -> None:
        """A load step settled: hand the newest to the animation thread."""
        self.progress.on_load_step(picture.load_step, picture.load_steps)
        try:
            self._motions.get_nowait()  # a newer frame replaces one not drawn yet
        except queue.Empty:
            pass
        self._motions.put_nowait(picture)

    def _animator(self) -> None:
        """Draw each load step of a simulated retraction as the solver settles it, the arm following the
        carry waypoints: the tissue moves while the solve goes on."""
        while not self._closed.is_set():
            try:
                picture = self._motions.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self.console.animate(picture.tissue, arm_links=picture.arm_links)
                self.refresh_panels()
            except ValueError:  # the view on screen is not this tissue
                pass
            except Exception:
                LOG.exception("console animation failed")

    # ------------------------------------------------------------------ commands
    def on_command(self, command: oc.OperatorCommand) -> None:
        """Handle one operator command (called on a viser worker thread)."""
        if isinstance(command, oc.EmergencyStop):
            self.port.emergency_stop()
            self.console.show_stopped()  # the status line first, ahead of the full redraw
            self.refresh_soon()  # on the redraw thread: the E-STOP line (and the endpoint's answer) never waits for it
            return
        if isinstance(command, oc.ShowStep):
            self._show_step(command)
            return
        on_screen = self.console.on_screen(command.client_id)  # what that tab showed as the command came
        outcome = self.port.send(command, on_screen)
        if isinstance(outcome, Refusal):
            self.console.refuse(command, outcome.reason)
        self.refresh()

    def _show_step(self, command: oc.ShowStep) -> None:
        """Show the tab that asked a stored step (display only: nothing is re-run, other tabs stay live)."""
        snapshot = self.port.snapshot()
        if command.target_step >= snapshot.step_index:
            self.console.show_live(command.client_id)
            return
        record = self.port.stored_step(command.target_step)
        if record is None:
            self.console.refuse(command, f"there is no stored step {command.target_step}")
            return
        # Only that step's state: its map and cloud, the tissue at rest (not the live, maybe lifted, one), no arm.
        self.console.show_stored(command.client_id, stored_view(
            record, self.port.session, self._surroundings(at_rest=True), live_step=snapshot.step_index,
            acquisition=snapshot.acquisition))

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        """Start the loop (its port checks the registration, if asked), show the first view and redraw on
        every event."""
        self._started_s = time.monotonic()
        self.port.start()
        self.console.arm.show_registration(registration_markdown(self.port.registration, self.port.start_check))
        frame = self.port.first_frame()
        if frame is not None:  # a simulated camera: show the scene before the first step
            self.camera_feed.on_frame(frame)
        self.refresh()
        self._helpers = (threading.Thread(target=self._refresher, name="console-refresh", daemon=True),
                         threading.Thread(target=self._animator, name="console-animation", daemon=True))
        for thread in self._helpers:
            thread.start()
        settle_the_heap()

    def join(self, timeout_s: float | None = None) -> None:
        """Wait for the loop thread to end."""
        self.port.join(timeout_s)

    def close(self, timeout_s: float = 30.0) -> None:
        """Stop the loop and end the controller's threads.

        A console that goes away must not leave the arm moving or a gate waiting for nobody: an
        unfinished loop is emergency-stopped (the driver halts at once, the interrupted step commits
        nothing), then the loop, refresh and animation threads are joined. Raises ``TimeoutError``
        naming the threads still running after ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        alive = []
        try:
            self.port.close(timeout_s)  # the e-stop first, then the loop thread's end
        except TimeoutError:
            alive.append("dissection-loop")
        self._closed.set()
        self._unsubscribe()
        for thread in self._helpers:
            thread.join(max(0.0, deadline - time.monotonic()))
        alive += [t.name for t in self._helpers if t.is_alive()]
        if alive:
            raise TimeoutError(f"console threads still running after {timeout_s:.0f} s: {', '.join(alive)}")


def settle_the_heap() -> None:
    """Keep what the console was built from out of the garbage collector's full collections (issue 24).

    A full (generation 2) collection holds the interpreter lock while it scans every tracked object, and
    every thread waits, the E-STOP's included. A started console holds about 440,000 (torch, viser, the
    scene, the classifier), all alive until it stops, and a burst of 500 tokenless logins allocates enough
    to set off full collections: they took up to 517 ms, the slowest E-STOP presses under the flood. So
    the garbage there is now is collected once and the survivors are frozen (``gc.freeze``: moved to a
    generation the collector never scans; refcounting still frees them). Later full collections scan only
    what came after (about 33,000 objects: tens of ms). Cyclic garbage among the frozen objects would never
    be collected; they are the console's own long-lived objects.
    """
    gc.collect()
    gc.freeze()
