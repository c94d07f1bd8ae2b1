"""Session store: every step of every run in one SQLite file (WAL), replayable and resumable.

``SessionStore(path)`` creates or opens the file; ``create_session(SessionInfo)`` starts a run;
``append_step(session_id, StepRecord)`` commits one step atomically; ``last_step`` is what a resumed run
continues from; :class:`Replay` steps through a stored run.
"""

from bro_console.records import StoredSession
from bro_console.store.codec import CorruptBlobError
from bro_console.store.replay import Replay
from bro_console.store.session_store import (
    SessionNotFoundError,
    SessionStore,
    StepNotFoundError,
    StepOrderError,
    StepSummary,
)

__all__ = [
    "CorruptBlobError",
    "Replay",
    "SessionNotFoundError",
    "SessionStore",
    "StepNotFoundError",
    "StepOrderError",
    "StepSummary",
    "StoredSession",
]
