"""The operator console: one viser server, the shared 3D view and status, a control panel per operator tab.

How a loop plugs in (what :class:`bro_console.console.controller.ConsoleController` does)::

    console = Console(on_command=controller.on_command)  # prints http://127.0.0.1:8080/?token=...
    console.show(view)                                   # every change of state (new step, proposal, gate)
    console.animate(tissue_vertices, arm_links=links)    # every solver frame of a retraction (cheap)
    console.refuse(cmd, "q* is not on the lifted side")  # the loop refused cmd: that tab shows why
    console.show_stored(client_id, stored_view)          # step-through: that tab alone shows a stored step
    console.camera.show(image, caption); console.arm.show(readout); console.status.show_progress(...)

``on_command`` is called from viser's worker threads, one call per operator action. It must not act on the
loop there: the controller turns each command into a loop command and puts it into the loop's queue
(:mod:`bro_console.loop.shared_state`), which only the loop thread applies; the E-STOP alone is acted on
at once. Every command carries the client id and the step (and, for decisions, the gate) that was on
screen: the loop refuses it when that is no longer what is pending.

Access: every HTTP request and websocket handshake passes :mod:`~bro_console.console.web_guard` (login,
Origin, CSP, caps); :mod:`~bro_console.console.access` holds the sessions and decides operator or viewer per
tab; the E-STOP takes :mod:`~bro_console.console.estop`'s line, never viser's worker pool.

From another machine: keep ``host="127.0.0.1"`` and tunnel, ``ssh -L 8080:127.0.0.1:8080 user@console-host``,
then open the printed URL locally. viser's public share tunnel is disabled.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from typing import Callable

import numpy as np
import viser

from bro_console.loop import commands as oc
from bro_console.console.access import DEFAULT_SESSION_TTL_S, AccessGate, Session, SessionRegistry, new_token, operator_url
from bro_console.console.estop import STOPPED_STATUS, EmergencyStopLine, Press
from bro_console.console.stop_endpoint import StopEndpoint
from bro_console.console.web_guard import CLOSE_SESSION_ENDED, WebGuard, control_id
from bro_console.console.display_panel import DisplayCallbacks, DisplayPanel, stored_notice
from bro_console.console.geometry import Viewpoint
from bro_console.console.panels import INSPECTOR_STEPS, OperatorPanel
from bro_console.console.scene import ConsoleScene, SceneOptions
from bro_console.console.status_panels import (ArmPanel, CameraPanel, StatusPanel, StepMetricsRow, SummaryPanel,
                                               dock_left_column)
from bro_console.console.view_state import ArmLinkMesh, ConsoleView
from bro_console.console.rules import MIN_DWELL_S
from bro_console.loop.array_types import Floats
from bro_console.loop.gates import OnScreen


class ShareTunnelDisabledError(RuntimeError):
    """Raised when anything asks the console's server for a public share URL."""


class Console:
    """The operator console.

    Args:
        on_command: receives every command an operator issues (called on a viser worker thread).
        host: interface to bind; 127.0.0.1 by default (reach it from elsewhere through an SSH tunnel).
        port: TCP port; 0 picks a free one.
        token: the operator token; default: a fresh :func:`~bro_console.console.access.new_token`.
        scene_options: appearance of the 3D view.
        print_url: print the operator URL (with the token) once, at start.
        viewers: admit browsers without an operator session as read-only viewers (False: operators only).
        max_viewers: viewers connected at once (more are refused).
        session_ttl_s: lifetime of an operator session (the server ends it then; log in again).
        viewer_admissions: (burst, per second) of viewers admitted, and
        refusal_delay_s: how long a refused viewer waits for its 503 (both: see
            :class:`~bro_console.console.web_guard.WebGuard`).
        min_dwell_s: how long a tab must have shown a proposal before it may approve or skip it.
    """

    def __init__(self, *, on_command: oc.CommandCallback, host: str = "127.0.0.1", port: int = 8080,
                 token: str | None = None, scene_options: SceneOptions | None = None,
                 print_url: bool = True, viewers: bool = True, max_viewers: int = 8,
                 session_ttl_s: float = DEFAULT_SESSION_TTL_S,
                 viewer_admissions: tuple[float, float] = (8.0, 0.5), refusal_delay_s: float = 1.0,
                 min_dwell_s: float = MIN_DWELL_S) -> None:
        self._on_command = on_command
        self.min_dwell_s = min_dwell_s
        self._lock = threading.RLock()
        self._panels: dict[int, OperatorPanel] = {}
        self._displays: dict[int, DisplayPanel] = {}
        self._stored: dict[int, ConsoleScene] = {}  # tabs looking at a stored step: their shadowing scene
        self._overlays: dict[int, viser.NotificationHandle] = {}  # ... and the notice over their 3D view
        self._history: dict[int, dict[str, Floats]] = {}  # the inspector's: the last INSPECTOR_STEPS steps' layers
        self._metrics: dict[int, StepMetricsRow] = {}
        self.token = token or new_token()
        self.sessions = SessionRegistry(self.token, ttl_s=session_ttl_s)
        self.guard = WebGuard(self.sessions, viewers=viewers, max_viewers=max_viewers, bind_host=host,
                              viewer_admissions=viewer_admissions, refusal_delay_s=refusal_delay_s)
        self.server = self.guard.start(host=host, port=port, label="bro-console")
        self.server.request_share_url = _refuse_share_url  # type: ignore[method-assign]
        self.server.gui.configure_theme(show_share_button=False, show_logo=False, control_width="large")
        self._scene_options = scene_options or SceneOptions()
        self.scene = ConsoleScene(self.server, options=self._scene_options)
        self.status = StatusPanel(self.server)
        self.summary = SummaryPanel(self.server)
        self._record_file: Callable[[], bytes] | None = None  # the finished run's record (the summary's download)
        self.summary.download.on_click(self._download_record)
        self.camera = CameraPanel(self.server)
        self.arm = ArmPanel(self.server, panel=self.status.panel)
        dock_left_column(self.camera, self.status)
        self._estop = EmergencyStopLine(self._emergency_stop)
        self._latched_now: threading.Event | None = None  # the press being carried out, on the E-STOP line
        self.stop_endpoint = StopEndpoint(self.guard, host=host, console_port=self.server.get_port(),
                                          press=self._endpoint_press)
        self.guard.stop_port = self.stop_endpoint.port
        self.gate = AccessGate(self.server, self.guard, on_operator=self._add_operator, on_viewer=self._add_viewer,
                               on_leave=self._remove_client)
        self.scene.on_pick(self.pick)
        self.host = host
        self.port = self.server.get_port()
        if host not in ("127.0.0.1", "localhost", "::1"):
            print(f"bro-console: listening on {host}, reachable from other machines over plain HTTP (the token "
                  "and the session cookie travel unencrypted; prefer 127.0.0.1 and an SSH tunnel)",
                  file=sys.stderr, flush=True)
        if print_url:
            print(f"bro-console operator URL (keep it private): {self.url}", flush=True)

    @property
    def url(self) -> str:
        """The operator URL, token included."""
        return operator_url(self.host, self.port, self.token)

    @property
    def view(self) -> ConsoleView | None:
        """The view on screen (None before the first :meth:`show`)."""
        return self.scene.view

    def inspector_history(self) -> dict[int, dict[str, Floats]]:
        """A copy of the layers the inspector can read, by step: the last ``INSPECTOR_STEPS`` steps shown."""
        with self._lock:
            return {step: dict(layers) for step, layers in self._history.items()}

    def metrics_steps(self) -> list[int]:
        """The steps whose metrics the summary holds (every step shown), in order."""
        with self._lock:
            return sorted(self._metrics)

    def operator_panel(self, client_id: int) -> OperatorPanel | None:
        """The control panel of operator tab ``client_id`` (None for a viewer or a tab that is gone)."""
        with self._lock:
            return self._panels.get(client_id)

    def display_panel(self, client_id: int) -> DisplayPanel | None:
        """The display panel (layers, step-through, camera presets) of tab ``client_id``, viewer or operator."""
        with self._lock:
            return self._displays.get(client_id)

    def on_screen(self, client_id: int) -> OnScreen:
        """What tab ``client_id`` shows now, as a decision it sends is stamped with: the live proposal its
        panel drew and since when, or the stored step it shows (a tab without an operator panel shows no
        proposal it could decide)."""
        with self._lock:
            panel = self._panels.get(client_id)
            stored = self._stored.get(client_id)
        if panel is None:
            step = None if stored is None or stored.view is None else stored.view.step
            return OnScreen(None, step, 0.0, self.min_dwell_s)
        return panel.on_screen()

    def display_ids(self) -> frozenset[int]:
        """The tabs that have a display panel now (every connected tab once it is set up)."""
        with self._lock:
            return frozenset(self._displays)

    def show(self, view: ConsoleView) -> None:
        """Draw the live ``view`` for every browser (a tab looking at a stored step keeps it) and bring every
        panel in line with it."""
        with self._lock:
            self.scene.draw(view)
            layer = self.scene.layer or next(iter(view.layers))
            if view.metrics_step is not None:  # plotted at the step they belong to, as a replay does
                self._history[view.metrics_step] = {name: np.asarray(v).copy() for name, v in view.layers.items()}
                for old in sorted(self._history)[:-INSPECTOR_STEPS]:  # kept: what the inspector draws, no more
                    del self._history[old]
                self._metrics[view.metrics_step] = StepMetricsRow.of(view)
            self.status.show(view, layer, self._metrics)
            for panel in self._panels.values():
                panel.show(view)
            for display in self._displays.values():
                display.show(view, layer)

    def show_stopped(self, alone_s: float = 0.05) -> None:
        """Put the E-STOP on every tab's status line at once: one small message, flushed and given
        ``alone_s`` to leave in a window of its own before the caller queues the full redraw, so no tab
        waits for the scene to be serialised (or parsed) to see the stop. Called after the loop has
        stopped; takes no lock (a redraw may hold the console's). The E-STOP endpoint's press being carried
        out is confirmed first (its answer need not wait for viser)."""
        if self._latched_now is not None:
            self._latched_now.set()
        view = self.scene.view
        self.status.status.content = f"step {0 if view is None else view.step}: {STOPPED_STATUS}"
        self.server.flush()
        time.sleep(alone_s)

    def show_summary(self, text: str, record_file: Callable[[], bytes]) -> None:
        """Show the end-of-run summary ``text`` (markdown) to every tab; its download button hands an operator
        ``record_file()`` (the run's record, JSON)."""
        with self._lock:
            self._record_file = record_file
        self.summary.show(text)

    def _download_record(self, event: viser.GuiEvent) -> None:
        client = event.client
        with self._lock:
            record_file = self._record_file
        if client is None or record_file is None:
            return
        if not self.gate.is_operator(client.client_id):
            client.add_notification("Operators only", "Log in as the operator to download the run's record.",
                                    auto_close_seconds=5.0)
            return
        client.send_file_download("bro-console-run.json", record_file(), save_immediately=True)

    def show_stored(self, client_id: int, view: ConsoleView) -> None:
        """Tab ``client_id`` alone shows the stored step ``view`` (its scene nodes shadow the live ones)."""
        with self._lock:
            display = self._displays.get(client_id)
            client = self.server.get_clients().get(client_id)
            if display is None or client is None:
                return
            scene = self._stored.get(client_id)
            if scene is None:
                scene = ConsoleScene(self.server, options=dataclasses.replace(
                    self._scene_options, show_cloud=self.scene.cloud_visible, tissue_style=self.scene.tissue_style),
                    scene=client.scene, clickable=False)
                self._stored[client_id] = scene
            hidden_arm = tuple(self.scene.handles.arm_links) if self.scene.view is not None else ()
            scene.draw(dataclasses.replace(view, stored=True), layer=self._layer_for(view))
            scene.hide_arm_links(hidden_arm)
            display.show(dataclasses.replace(view, stored=True), self._layer_for(view), live=False)
            title, body = stored_notice(view.step, view.newest_step)
            overlay = self._overlays.get(client_id)
            if overlay is None:
                self._overlays[client_id] = client.add_notification(title, body, with_close_button=False,
                                                                    color="yellow")
            else:
                overlay.title, overlay.body = title, body
            panel = self._panels.get(client_id)
            if panel is not None:
                panel.show_stored(view.step)  # its controls act on nothing it does not show

    def show_live(self, client_id: int) -> None:
        """Tab ``client_id`` returns to the live view (its stored step's nodes are removed)."""
        with self._lock:
            scene = self._stored.pop(client_id, None)
            if scene is not None:
                scene.remove()
            overlay = self._overlays.pop(client_id, None)
            if overlay is not None:
                overlay.remove()
            display = self._displays.get(client_id)
            if display is not None:
                display.back_to_live()
            panel = self._panels.get(client_id)
            if panel is not None:
                panel.show_live()

    def showing_stored(self, client_id: int) -> int | None:
        """The stored step tab ``client_id`` looks at, or None when it shows the live view."""
        with self._lock:
            scene = self._stored.get(client_id)
            return None if scene is None or scene.view is None else scene.view.step

    def _layer_for(self, view: ConsoleView) -> str:
        layer = self.scene.layer
        return layer if layer in view.layers else next(iter(view.layers))

    def animate(self, tissue_vertices: Floats, *, arm_links: tuple[ArmLinkMesh, ...] | None = None) -> None:
        """One animation frame of a retraction: move the tissue surface (and the arm), nothing else.

        Args:
            tissue_vertices: (V, 3) metres, scene frame; same vertex count and faces as the view shown.
            arm_links: the arm at this frame (None: unchanged).
        """
        with self._lock:
            self.scene.animate(tissue_vertices, arm_links=arm_links)

    def refuse(self, command: oc.OperatorCommand, reason: str) -> None:
        """Show ``reason`` to the tab that issued ``command`` (the loop refused it; nothing was executed)."""
        with self._lock:
            panel = self._panels.get(command.client_id)
        if panel is not None:
            panel.show_refusal(reason)

    def stop(self) -> None:
        """Close the server (every browser disconnects)."""
        self.guard.stop()
        self.stop_endpoint.stop()
        self._estop.close()
        self.server.stop()

    def set_layer(self, name: str) -> None:
        """Colour the heat map by layer ``name`` of the current view, for every browser."""
        with self._lock:
            self.scene.set_layer(name)
            if self.scene.view is not None:
                self.status.show(self.scene.view, name, self._metrics)
            for scene in self._stored.values():
                if scene.view is not None and name in scene.view.layers:
                    scene.set_layer(name)
            for display in self._displays.values():
                display.select_layer(name)

    def set_cloud_visible(self, visible: bool) -> None:
        """Show or hide the observed cloud, for every browser."""
        with self._lock:
            for scene in (self.scene, *self._stored.values()):
                scene.set_cloud_visible(visible)
            for display in self._displays.values():
                display.set_cloud(visible)

    def set_tissue_style(self, style: str) -> None:
        """Draw the tissue as a wireframe, a translucent shell or not at all, for every browser."""
        with self._lock:
            for scene in (self.scene, *self._stored.values()):
                scene.set_tissue_style(style)
            for display in self._displays.values():
                display.set_tissue(style)

    def camera_preset(self, client_id: int, preset: str) -> None:
        """Move tab ``client_id``'s camera to ``preset`` (one of :data:`~bro_console.console.scene.CAMERA_PRESETS`):
        "camera" puts it where the depth camera is, with its field of view and its image's up, so the 3D view
        shows what the camera panel shows; the others restore the default field of view and z up."""
        client = self.server.get_clients().get(client_id)
        if client is None or self.scene.view is None:
            return
        if preset == "camera":
            viewpoint = self.scene.camera_viewpoint()
            if viewpoint is None:
                return
        else:
            eye, target = self.scene.framing(preset)
            viewpoint = Viewpoint(eye, target, np.array([0.0, 0.0, 1.0]), self.server.initial_camera.fov)
        with client.atomic():
            client.camera.fov = viewpoint.fov_rad
            client.camera.up_direction = viewpoint.up
            client.camera.position = viewpoint.eye
            client.camera.look_at = viewpoint.target

    def _add_display(self, client: viser.ClientHandle, *, operator: bool) -> DisplayPanel:
        client_id = client.client_id
        callbacks = DisplayCallbacks(self.set_layer, self.set_cloud_visible, self.set_tissue_style,
                                     self._request_step, self.camera_preset)
        with self._lock:
            display = DisplayPanel(
                client, callbacks=callbacks, view=self.scene.view, layer=self.scene.layer,
                cloud_visible=self.scene.cloud_visible, tissue_style=self.scene.tissue_style,
                shared_controls=operator)
            self._displays[client_id] = display
        return display

    def _request_step(self, client_id: int, step: int) -> None:
        """Step-through is display-only: any tab (viewer or operator) may look at a stored step."""
        view = self.scene.view
        self._on_command(oc.ShowStep(client_id=client_id, step=0 if view is None else view.step,
                                     target_step=step))

    def _add_viewer(self, client: viser.ClientHandle) -> None:
        """A viewer tab arrived (called by the gate, never at the same time as :meth:`_remove_client`)."""
        display = self._add_display(client, operator=False)
        # The viewer's own display controls (step-through, camera): their own, larger message budget.
        self.guard.allow_viewer_controls(client.client_id, (control_id(c) for c in display.own_controls))

    def _add_operator(self, client: viser.ClientHandle, session: Session) -> None:
        client_id = client.client_id
        display = self._add_display(client, operator=True)
        with self._lock:
            panel = OperatorPanel(client, emit=lambda command: self._emit(client_id, command),
                                  view=self.scene.view, history=self._history, min_dwell_s=self.min_dwell_s,
                                  review=display.review)
            self._panels[client_id] = panel

        # The E-STOP skips viser's worker pool: an async callback runs on the event loop and only hands
        # the press to the E-STOP line's own thread (the panel's own pool callback is dropped in _emit).
        async def emergency_stop(_event: viser.GuiEvent) -> None:
            self._estop.press(Press(client_id))

        panel.emergency_stop.on_click(emergency_stop)

    def _emit(self, client_id: int, command: oc.OperatorCommand) -> None:
        """Forward a command of tab ``client_id`` stamped with its operator session, if that is still live."""
        if isinstance(command, oc.EmergencyStop):
            return  # already on its way through the E-STOP line (see _add_operator)
        session = self.gate.session(client_id)
        if session is None:
            with self._lock:
                panel = self._panels.get(client_id)
            if panel is not None:
                panel.show_refusal("your operator session has ended; log in again")
            self.guard.close_client(client_id, CLOSE_SESSION_ENDED, "operator session ended")
            return
        self._on_command(dataclasses.replace(command, session=session.label))

    def _emergency_stop(self, press: Press) -> None:
        """On the E-STOP line's thread: stop, whatever the state of the session (stopping is always allowed)."""
        view = self.scene.view  # no lock: a stop must not wait for a redraw
        label = press.session
        if not label and press.client_id is not None:
            session = self.gate.session(press.client_id)
            label = "" if session is None else session.label
        self._latched_now = press.latched  # set by show_stopped, once the loop has latched the stop
        try:
            self._on_command(oc.EmergencyStop(
                client_id=oc.ESTOP_ENDPOINT if press.client_id is None else press.client_id,
                step=0 if view is None else view.step, session=label))
        finally:
            self._latched_now = None

    def _endpoint_press(self, session: Session, latched: threading.Event) -> None:
        """A press through the E-STOP endpoint (:mod:`~bro_console.console.stop_endpoint`), on its thread."""
        self._estop.press(Press(None, session.label, latched))

    def _remove_client(self, client: viser.ClientHandle) -> None:
        """A tab left (called by the gate once per tab it built): forget everything kept for it."""
        with self._lock:
            panel = self._panels.pop(client.client_id, None)
            if panel is not None:
                panel.close()
            self._displays.pop(client.client_id, None)
            self._stored.pop(client.client_id, None)  # its nodes went with the connection
            self._overlays.pop(client.client_id, None)
        self.guard.allow_viewer_controls(client.client_id, ())

    def connection_tables(self) -> dict[str, int]:
        """Entries of every per-tab table (the console's, the gate's and the guard's), for leak tests."""
        with self._lock:
            tables = {"panels": len(self._panels), "displays": len(self._displays), "stored": len(self._stored),
                      "overlays": len(self._overlays)}
        return {**tables, **self.gate.connection_tables(), **self.guard.connection_tables()}

    def pick(self, client_id: int, index: int) -> None:
        """Tab ``client_id`` clicked query point ``index`` in the 3D view (what viser's scene-click callback
        calls): an operator's panel inspects it, or edits in its edit mode; a viewer's click changes nothing."""
        with self._lock:
            panel = self._panels.get(client_id)
            view = self.scene.view
        if panel is None or view is None or not self.gate.is_operator(client_id):
            return  # a viewer's click changes nothing
        panel.pick(index)  # inspects; edits q* or the cut only in the panel's edit mode


def _refuse_share_url(verbose: bool = True) -> str | None:
    raise ShareTunnelDisabledError("the console never opens viser's public share tunnel; use an SSH tunnel")
