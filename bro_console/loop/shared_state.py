"""What the loop thread shares with every other thread: one lock, one immutable snapshot, one command queue.

Threads (who owns what):

- the **loop thread** (whichever thread runs :meth:`DissectionLoop.step`) owns the loop's committed state
  and is the only thread that applies operator commands: it takes them from the queue in the order they
  were put there, at a gate while it waits for a decision and between a step's stages;
- **any other thread** (viser's workers, scripts, tests) reads :class:`LoopSnapshot` objects (immutable,
  replaced as a whole under the lock) and puts :data:`Command` objects (:mod:`bro_console.loop.commands`)
  into the queue; each put returns a :class:`concurrent.futures.Future` that the loop thread completes with
  a :class:`CommandResult`;
- the **emergency stop** is the one exception: it is never queued. ``DissectionLoop.emergency_stop`` sets
  the latched flag here and stops the driver on the calling thread, so nothing the loop does can delay it.

A decision names the gate it was made for by ``gate_id`` (a counter raised each time a gate opens): a click
made while the screen showed one proposal can never decide a later one.
"""

from __future__ import annotations

import threading
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import TypedDict, Union, Unpack

from bro_console.loop.commands import Pause, ResetStop, Resume, SetAcquisition, SetMode
from bro_console.loop.gates import Decision, GateProposal, RetractionProposal
from bro_console.records import Gate


@dataclass(frozen=True)
class Decide:
    """Offer ``decision`` to the gate it names (see :class:`~bro_console.loop.gates.Decision`)."""

    decision: Decision


Command = Union[Pause, Resume, SetMode, SetAcquisition, ResetStop, Decide]
"""What the loop thread's queue holds: the loop's own commands (:mod:`bro_console.loop.commands`, as a
front end sent them, naming its tab and step) and gate decisions."""


@dataclass(frozen=True)
class CommandResult:
    """What the loop thread did with a command.

    Attributes:
        accepted: whether it was applied.
        reason: why not (empty when accepted).
        sequence: the command's place in the queue (1, 2, ...: the order it was applied in).
    """

    accepted: bool
    reason: str = ""
    sequence: int = 0


@dataclass(frozen=True)
class AppliedCommand:
    """One entry of the audit trail: which command the loop thread applied, in which order, on which thread."""

    sequence: int
    command: Command
    result: CommandResult
    thread_id: int


@dataclass(frozen=True, eq=False)
class LoopSnapshot:
    """The loop as other threads may see it; never changed in place (a new one replaces it).

    Attributes:
        state: one of :data:`bro_console.loop.engine.STATES`.
        step_index: the step in progress (or next to run).
        paused, mode, acquisition: the operator's settings as the loop thread last applied them.
        gate: "retraction" / "incision" / "cut" while a gate waits for a decision, else None.
        gate_id: counter of opened gates; the id of the open gate (or of the last one).
        revision: the open gate's proposal revision: 0 as planned, +1 per accepted override or revert.
        proposal: the open gate's proposal (after any accepted override), else None.
        planned: the open gate's proposal as the planner made it (before any override), else None.
        executing: the retraction being carried out, from its approval until the tissue is released.
        finished: the dissection is over; emergency_stopped: the latched e-stop.
        fault: why the last step was not completed, or None.
    """

    state: str = "idle"
    step_index: int = 0
    paused: bool = False
    mode: str = "autonomous"
    acquisition: str = "ei"
    gate: Gate | None = None
    gate_id: int = 0
    revision: int = 0
    proposal: GateProposal | None = None
    planned: GateProposal | None = None
    executing: RetractionProposal | None = None
    finished: bool = False
    emergency_stopped: bool = False
    fault: str | None = None


class SnapshotChanges(TypedDict, total=False):
    """The fields of a :class:`LoopSnapshot` the loop thread changes, by name (:meth:`SharedLoopState.update`)."""

    state: str
    step_index: int
    paused: bool
    mode: str
    acquisition: str
    gate: Gate | None
    gate_id: int
    revision: int
    proposal: GateProposal | None
    planned: GateProposal | None
    executing: RetractionProposal | None
    finished: bool
    emergency_stopped: bool
    fault: str | None


class SharedLoopState:
    """The lock, snapshot and command queue of one loop (module docstring).

    Args:
        snapshot: the initial snapshot.
        audit_length: how many applied commands the audit trail keeps.
    """

    def __init__(self, snapshot: LoopSnapshot, audit_length: int = 1000) -> None:
        self._cond = threading.Condition()
        self._snapshot = snapshot
        self._queue: deque[tuple[int, Command, Future[CommandResult]]] = deque()
        self._sequence = 0
        self._audit: deque[AppliedCommand] = deque(maxlen=audit_length)
        self._estop = threading.Event()

    # ------------------------------------------------------------------ any thread
    def snapshot(self) -> LoopSnapshot:
        """The current snapshot."""
        with self._cond:
            return self._snapshot

    def put(self, command: Command) -> Future[CommandResult]:
        """Queue ``command`` for the loop thread; the future completes when it has been applied or refused."""
        future: Future[CommandResult] = Future()
        with self._cond:
            self._sequence += 1
            self._queue.append((self._sequence, command, future))
            self._cond.notify_all()
        return future

    def audit(self) -> tuple[AppliedCommand, ...]:
        """The commands applied so far (oldest first, at most ``audit_length``)."""
        with self._cond:
            return tuple(self._audit)

    @property
    def emergency_stopped(self) -> bool:
        """True once :meth:`latch_emergency_stop` was called."""
        return self._estop.is_set()

    def latch_emergency_stop(self) -> None:
        """Latch the e-stop and wake the loop thread (callable from any thread, never blocks on the loop)."""
        self._estop.set()
        with self._cond:
            self._snapshot = replace(self._snapshot, emergency_stopped=True, state="stopped", gate=None,
                                     proposal=None, planned=None)
            self._cond.notify_all()

    def clear_emergency_stop(self) -> LoopSnapshot:
        """Unlatch the e-stop (the loop thread, applying :class:`ResetStop`); the loop stays paused."""
        with self._cond:
            self._estop.clear()
            self._snapshot = replace(self._snapshot, emergency_stopped=False, paused=True, state="paused",
                                     executing=None)
            self._cond.notify_all()
            return self._snapshot

    # ------------------------------------------------------------------ the loop thread
    def update(self, **changes: Unpack[SnapshotChanges]) -> LoopSnapshot:
        """Replace the snapshot with ``changes`` applied (after an e-stop the state stays "stopped")."""
        with self._cond:
            if self._estop.is_set():
                changes["emergency_stopped"], changes["state"] = True, "stopped"
            self._snapshot = replace(self._snapshot, **changes)
            self._cond.notify_all()
            return self._snapshot

    def take(self) -> list[tuple[int, Command, Future[CommandResult]]]:
        """Every queued command, oldest first (cancelled ones dropped); the queue is then empty."""
        with self._cond:
            taken = list(self._queue)
            self._queue.clear()
        return [item for item in taken if item[2].set_running_or_notify_cancel()]

    def record(self, sequence: int, command: Command, result: CommandResult) -> None:
        """Add an applied command to the audit trail (with the applying thread)."""
        with self._cond:
            self._audit.append(AppliedCommand(sequence, command, result, threading.get_ident()))

    def wait(self, timeout_s: float, *, wake_on_estop: bool = True) -> None:
        """Sleep until a command arrives, the e-stop latches or ``timeout_s`` passes. With
        ``wake_on_estop=False`` (waiting for Reset stop while latched) a latched e-stop does not end the
        sleep, so a stopped loop sleeps rather than spins."""
        with self._cond:
            if not self._queue and not (wake_on_estop and self._estop.is_set()):
                self._cond.wait(timeout_s)
