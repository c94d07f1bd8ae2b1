"""Step forward and back through a stored session without re-running anything.

The console's step-through demo and posterior inspection read every step from the store; nothing is
recomputed, so what is shown is bit-for-bit what the run produced.
"""

from __future__ import annotations

from collections import OrderedDict

from bro_console.records import StepRecord
from bro_console.store.session_store import SessionStore


class Replay:
    """A cursor over the steps of one stored session.

    ``len(replay)`` steps, positions 0 .. len - 1; the cursor starts at 0. ``next()``, ``previous()`` and
    ``seek(i)`` move it and return the step there; moving past either end raises IndexError and leaves
    the cursor where it was. Recently visited steps are cached (``cache_size`` of them, several MB each).
    :meth:`refresh` picks up steps a running session has committed since.

    Args:
        store: the session store.
        session_id: the session to replay; SessionNotFoundError if absent.
        cache_size: decoded steps kept in memory, >= 1.
    """

    def __init__(self, store: SessionStore, session_id: int, *, cache_size: int = 4) -> None:
        if cache_size < 1:
            raise ValueError(f"cache_size must be >= 1, got {cache_size}")
        self.store = store
        self.session_id = session_id
        stored = store.session(session_id)
        self.info = stored.info
        self._length = stored.n_steps
        self._position = 0
        self._cache: OrderedDict[int, StepRecord] = OrderedDict()
        self._cache_size = cache_size

    def __len__(self) -> int:
        return self._length

    @property
    def position(self) -> int:
        """Index of the current step."""
        return self._position

    @property
    def current(self) -> StepRecord:
        """The step at the cursor; IndexError if the session has no steps."""
        return self._load(self._position)

    def seek(self, index: int) -> StepRecord:
        """Move to step ``index`` (negative counts from the end, as for lists) and return it."""
        resolved = index + self._length if index < 0 else index
        if not 0 <= resolved < self._length:
            raise IndexError(f"step {index} is out of range: the session has {self._length} steps")
        record = self._load(resolved)
        self._position = resolved
        return record

    def next(self) -> StepRecord:
        """Move one step forward and return it; IndexError at the last step."""
        if self._position + 1 >= self._length:
            raise IndexError(f"already at the last step ({self._position})")
        return self.seek(self._position + 1)

    def previous(self) -> StepRecord:
        """Move one step back and return it; IndexError at the first step."""
        if self._position == 0:
            raise IndexError("already at the first step (0)")
        return self.seek(self._position - 1)

    def refresh(self) -> int:
        """Re-read the step count (a live session may have grown); returns it."""
        self._length = self.store.session(self.session_id).n_steps
        return self._length

    def _load(self, index: int) -> StepRecord:
        if not 0 <= index < self._length:
            raise IndexError(f"step {index} is out of range: the session has {self._length} steps")
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        record = self.store.step(self.session_id, index)
        self._cache[index] = record
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return record
