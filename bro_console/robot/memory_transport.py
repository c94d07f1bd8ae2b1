"""An in-memory CRTK transport: the dVRK driver talks to an :class:`~bro_console.robot.emulator.EmulatedPsm` in
this process, with no ROS.

:class:`InMemoryTransport` implements :class:`~bro_console.robot.transport.CrtkTransport`. Its arm runs on a
thread of its own as :func:`~bro_console.robot.emulator.run_emulator` serves it on ROS topics: at every tick
(``rate_hz``) it applies the commands that arrived since the last tick, advances the emulated arm by one
period and "publishes" its state into the transport's :class:`~bro_console.robot.transport.LatestStates`
(stamped with the wall clock, received at ``time.monotonic()``). Commands are delivered asynchronously, as
over a network: a send never waits for the arm. :meth:`InMemoryTransport.kill_arm` makes the arm vanish (no
more state arrives, commands are lost) and :meth:`InMemoryTransport.start_arm` brings up a fresh one,
disabled and not homed, as a restarted dVRK console is. Every command sent is kept in
:attr:`InMemoryTransport.sent`, in order, for whoever wants to check what the driver asked for.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bro_console.robot.dh_kinematics import DhKinematics
from bro_console.robot.emulator import EmulatedPsm, EmulatorConfig
from bro_console.robot.transport import CachedStateReads, LatestStates, OperatingState, TimedJoints, TimedPose

COMMAND_KINDS = ("move_cp", "jaw/move_jp", "state_command")


@dataclass(frozen=True)
class SentCommand:
    """One command the transport sent.

    Attributes:
        kind: one of :data:`COMMAND_KINDS`.
        sent_s: ``time.monotonic()`` when it was sent.
        pose: the ``move_cp`` goal ((4, 4), arm base frame), else None.
        value: the jaw angle (rad) of ``jaw/move_jp`` or the ``state_command`` string, else None.
        delivered: whether an arm was running to receive it.
    """

    kind: str
    sent_s: float
    pose: np.ndarray | None = None
    value: float | str | None = None
    delivered: bool = True


class InMemoryTransport(CachedStateReads):
    """CRTK client of an emulated arm living in this process (see the module docstring).

    Args:
        arm: the arm's name (as a ROS namespace would be), e.g. ``"PSM1"``.
        config: the emulated arm's motion limits.
        rate_hz: ticks per second of the arm (state messages and command handling).
        outage_s: a ``measured_cp`` gap longer than this counts as an outage (see ``LatestStates``).
        start: start the arm at once (False: no arm until :meth:`start_arm`).
    """

    def __init__(self, arm: str = "PSM1", *, config: EmulatorConfig = EmulatorConfig(), rate_hz: float = 100.0,
                 outage_s: float = 0.5, start: bool = True) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.arm = arm
        self.config = config
        self.rate_hz = rate_hz
        self._latest = LatestStates(outage_s)
        self._lock = threading.Lock()
        self._sent: list[SentCommand] = []
        self._inbox: queue.SimpleQueue[Callable[[EmulatedPsm], object]] | None = None
        self._stop: threading.Event | None = None
        self._thread: threading.Thread | None = None
        self._ticks = 0
        if start:
            self.start_arm()

    # -- the arm (the other end of the link) ---------------------------------------------------------
    def start_arm(self) -> None:
        """Bring up a fresh emulated arm (DISABLED, not homed); no-op if one is running."""
        with self._lock:
            if self._thread is not None:
                return
            psm = EmulatedPsm(DhKinematics(scene_from_base=np.eye(4)), self.config)
            inbox: queue.SimpleQueue[Callable[[EmulatedPsm], object]] = queue.SimpleQueue()
            stop = threading.Event()
            self._inbox, self._stop = inbox, stop
            self._thread = threading.Thread(target=self._run, args=(psm, inbox, stop), name=f"{self.arm}-in-memory",
                                            daemon=True)
            self._thread.start()

    def kill_arm(self) -> None:
        """The arm vanishes at once: no more state arrives and later commands are lost."""
        with self._lock:
            thread, stop = self._thread, self._stop
            self._thread = self._stop = self._inbox = None
        if thread is not None and stop is not None:
            stop.set()
            thread.join()

    @property
    def arm_running(self) -> bool:
        with self._lock:
            return self._thread is not None

    @property
    def ticks(self) -> int:
        """Ticks the arms of this transport have made so far (each a ``1 / rate_hz`` s step of the arm)."""
        with self._lock:
            return self._ticks

    @property
    def sent(self) -> tuple[SentCommand, ...]:
        """Every command sent so far, oldest first."""
        with self._lock:
            return tuple(self._sent)

    def _run(self, psm: EmulatedPsm, inbox: queue.SimpleQueue[Callable[[EmulatedPsm], object]],
             stop: threading.Event) -> None:
        period = 1.0 / self.rate_hz
        names = psm.kinematics.joint_names
        next_tick = time.monotonic()
        while not stop.is_set():
            while True:
                try:
                    inbox.get_nowait()(psm)
                except queue.Empty:
                    break
            snap = psm.step(period)
            stamp, now = time.time(), time.monotonic()
            self._latest.put_measured_cp(TimedPose(snap.measured_cp, stamp, now))
            self._latest.put_joints("measured_js", TimedJoints(names, snap.measured_js, stamp, now))
            self._latest.put_joints("jaw/measured_js", TimedJoints(("jaw",), np.array([snap.jaw_rad]), stamp, now))
            self._latest.put_operating_state(OperatingState(snap.state, snap.is_homed, snap.is_busy, now))
            with self._lock:
                self._ticks += 1
            next_tick += period
            stop.wait(max(0.0, next_tick - time.monotonic()))

    def _deliver(self, sent: SentCommand, apply: Callable[[EmulatedPsm], object]) -> None:
        with self._lock:
            inbox = self._inbox
            self._sent.append(sent if inbox is not None else SentCommand(sent.kind, sent.sent_s, sent.pose,
                                                                          sent.value, delivered=False))
        if inbox is not None:
            inbox.put(apply)

    # -- CrtkTransport (the reads come from CachedStateReads) -----------------------------------------
    def commands_connected(self) -> bool:
        return self.arm_running

    def move_cp(self, pose: np.ndarray) -> None:
        goal = np.array(pose, dtype=np.float64)
        if goal.shape != (4, 4):
            raise ValueError(f"pose must have shape (4, 4), got {goal.shape}")
        self._deliver(SentCommand("move_cp", time.monotonic(), pose=goal), lambda psm: psm.move_cp(goal))

    def jaw_move_jp(self, angle_rad: float) -> None:
        angle = float(angle_rad)
        self._deliver(SentCommand("jaw/move_jp", time.monotonic(), value=angle), lambda psm: psm.jaw_move_jp(angle))

    def state_command(self, command: str) -> None:
        self._deliver(SentCommand("state_command", time.monotonic(), value=command),
                      lambda psm: psm.state_command(command))

    def close(self) -> None:
        """Stop the arm's thread."""
        self.kill_arm()
