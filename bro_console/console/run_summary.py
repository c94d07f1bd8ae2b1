"""The end-of-run summary: what the dissection did, from the stored steps, in words, and as a file to keep.

Pure functions of the step records (no viser, no loop): :func:`run_summary` counts, :func:`summary_markdown`
says it as the summary panel does, :func:`summary_file` is what its download button hands the browser.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from dataclasses import asdict, dataclass

from bro_console.console.wording import DECISION_WORDS, counted, decided_by, duration_words
from bro_console.records import GATES, StepRecord


OPERATOR = decided_by("console")
"""How a decision of an operator's tab is said ("by the operator"): the summary leaves it unsaid."""


@dataclass(frozen=True)
class RunSummary:
    """One finished run.

    Attributes:
        steps: steps completed (stored).
        why: why the run ended, in words ("the 3-step limit was reached").
        discs_cut, discs_left: attachment discs cut and still attached (None: unknown, a real robot).
        elapsed_s: wall-clock time from the console's start to the end of the run, seconds.
        working_s: of it, the time the loop's stages ran (moving, observing, mapping, planning), seconds.
        decisions: (gate, kind, who) -> how many, ``who`` as :func:`~bro_console.console.wording.decided_by`
            says it ("by the operator", "by the robot (autonomous mode)", "automatically (...)").
        session_id: the session in the store, or None (no store).
    """

    steps: int
    why: str
    discs_cut: int | None
    discs_left: int | None
    elapsed_s: float
    working_s: float
    decisions: dict[tuple[str, str, str], int]
    session_id: int | None = None


def run_summary(records: Iterable[StepRecord], *, why: str, discs_cut: int | None, elapsed_s: float,
                session_id: int | None = None) -> RunSummary:
    """The summary of a run whose stored steps are ``records`` (in step order; read once, none kept).

    Args:
        records: every stored step of the run.
        why: why it ended, in words.
        discs_cut: discs cut (None: unknown); the discs still attached are the last step's metric.
        elapsed_s: wall-clock seconds from start to end.
        session_id: the session in the store, or None.
    """
    tally: Counter[tuple[str, str, str]] = Counter()
    steps, working_s, left = 0, 0.0, None
    for record in records:
        tally.update((d.gate, d.kind, decided_by(d.operator)) for d in record.decisions)
        steps, working_s, left = steps + 1, working_s + record.total_seconds, record.metrics.discs_left
    return RunSummary(steps=steps, why=why, discs_cut=discs_cut, discs_left=left, elapsed_s=elapsed_s,
                      working_s=working_s, decisions=dict(tally), session_id=session_id)


def summary_markdown(summary: RunSummary) -> str:
    """The summary panel's text: steps, discs, time, decisions per gate, and how to keep the record."""
    lines = [f"**Run finished** after {counted(summary.steps, 'step')} ({summary.why})."]
    if summary.discs_left is not None:
        cut = "unknown" if summary.discs_cut is None else str(summary.discs_cut)
        lines.append(f"- **Discs** cut: {cut}; still attached: {summary.discs_left}")
    lines.append(f"- **Time**: {duration_words(summary.elapsed_s)} (the robot and the planner working: "
                 f"{duration_words(summary.working_s)}; the rest waited for decisions)")
    for gate in GATES:
        parts = [f"{n} {DECISION_WORDS.get(kind, kind)}" + ("" if who == OPERATOR else f" {who}")
                 for (g, kind, who), n in sorted(summary.decisions.items()) if g == gate]
        if parts:
            lines.append(f"- **{gate.capitalize()} decisions**: " + ", ".join(parts))
    if not summary.decisions:
        lines.append("- **Decisions**: none")
    keep = ("Download the record below (every step, as JSON)"
            + ("" if summary.session_id is None else
               f"; `bro-console sessions export <session file> {summary.session_id} <folder>` writes it in "
               "full, arrays included") + ".")
    lines.append(f"- **Keep it**: {keep}")
    return "\n".join(lines)


def summary_file(summary: RunSummary, steps: list[dict[str, object]]) -> bytes:
    """The download: the summary and every step's record (``steps``: the store's plain-JSON form of each)."""
    plain = {**asdict(summary), "decisions": [
        {"gate": g, "kind": k, "who": who, "count": n} for (g, k, who), n in sorted(summary.decisions.items())]}
    return json.dumps({"summary": plain, "steps": steps}, indent=1, allow_nan=False).encode()
