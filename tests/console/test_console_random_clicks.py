"""Issue 22: a seeded run of random operator actions in two operator tabs (Approve and Skip, at once or when
enabled, step-through back and forth, pause and resume, reloads) against the simulated loop, then every
decision in the session store and in the loop's audit trail is paired with the click that made it and what
the clicking tab's page showed at that moment: 0 decisions without such a click.

What a tab showed is read in the page itself, in the same script run as the click (nothing can change in
between): the proposal id its panel shows ("Proposal 7, revision 0"), whether its panel's banner says it
shows a stored step (the notice over the 3D view fades out on its own time, so it is not what counts), and
whether the button was enabled (a disabled button does nothing, as under a mouse). A decision is paired only
with a click of the same tab and kind, on an enabled button, in a tab that showed that very proposal live,
made before the decision reached the loop. The pairing is itself checked: a decision the console is handed
without any click is reported, and so are decisions paired with the wrong proposal, a stepped-back tab or a
disabled button.
"""

from __future__ import annotations

import random
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import pytest
from test_console_loop import _pid, _serving
from waits import visible, wait_until

from bro_console.loop import commands as oc
from bro_console.loop.settings import LoopSettings
from bro_console.loop.shared_state import Decide
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

pytest.importorskip("playwright")

SEED = 22
MIN_DWELL_S = 0.4
READY_TIMEOUT_MS = 2500
FINAL_READY_TIMEOUT_MS = 60_000  # the final phase must decide its incision gate (bounds a failure, never a pass)
MAX_LAG_S = 60.0  # a click reaches the loop within this (bounds a pairing, never a pass)
WEIGHTS = {"approve when ready": 30, "approve at once": 12, "skip when ready": 7, "previous step": 13,
           "next step": 6, "back to live": 11, "pause": 4, "resume": 9, "reload": 2}
BUTTONS = {"approve when ready": "Approve", "approve at once": "Approve", "skip when ready": "Skip",
           "previous step": "Previous step", "next step": "Next step", "back to live": "Back to live",
           "pause": "Pause", "resume": "Resume"}
KIND_OF_BUTTON = {"Approve": "approve", "Skip": "skip"}

_PAGE_STATE = r"""
const shown = (el) => el.getClientRects().length > 0 && getComputedStyle(el).visibility !== "hidden";
const text = document.body.innerText;
const tag = text.match(/Proposal (\d+), revision (\d+)/);
const stored = text.match(/Viewing stored step (\d+): back to live - Nothing/);  // the panel's banner
const named = (name) => [...document.querySelectorAll("button")].filter(
    (b) => shown(b) && (name === "Approve" ? /^Approve \(A\)( \d+ s)?$/.test(b.innerText.trim())
                        : name === "Skip" ? b.innerText.trim() === "Skip (S)" : b.innerText.trim() === name))[0] || null;
"""

CLICK = "(name) => {" + _PAGE_STATE + """
const button = named(name);
const enabled = button !== null && !button.disabled;
if (button !== null) { button.click(); }
return {proposal: tag ? [Number(tag[1]), Number(tag[2])] : null, stored: stored ? Number(stored[1]) : null,
        enabled: enabled};
}"""
"""Read what the tab shows and click button ``name`` in one script run (a disabled button ignores the click)."""

READY = "(name) => {" + _PAGE_STATE + """
const button = named(name);
return (button !== null && !button.disabled) || stored !== null || /Paused:/.test(text);
}"""
"""The tab could act with button ``name`` now, or never will until something else changes (stored, paused)."""


@dataclass(frozen=True)
class Click:
    """One click in a tab and what that tab's page showed at that moment.

    Attributes:
        tab: the tab's client id.  button: the button's label.  proposal: the proposal id the page showed
        (None: none).  stored: the stored step it showed (None: live).  enabled: the button took the click.
        clicked_s: just before the click, seconds since the epoch.
    """

    tab: int
    button: str
    proposal: tuple[int, int] | None
    stored: int | None
    enabled: bool
    clicked_s: float


@dataclass(frozen=True)
class MadeDecision:
    """A console decision as the store or the audit trail holds it: who (tab), what, on which proposal, when sent."""

    tab: int
    kind: str
    proposal: tuple[int, int]
    sent_s: float


def unpaired(decisions: Iterable[MadeDecision], clicks: Sequence[Click]) -> list[MadeDecision]:
    """The decisions no click explains: each is paired with an unused click of its tab and kind, made before
    it was sent (by at most MAX_LAG_S), on an enabled button, in a tab that showed that proposal live."""
    used: set[int] = set()
    left = []
    for decision in sorted(decisions, key=lambda d: d.sent_s):
        match = next((i for i, c in enumerate(clicks) if i not in used and c.tab == decision.tab
                      and KIND_OF_BUTTON.get(c.button) == decision.kind and c.enabled and c.stored is None
                      and c.proposal == decision.proposal
                      and c.clicked_s <= decision.sent_s <= c.clicked_s + MAX_LAG_S), None)
        if match is None:
            left.append(decision)
        else:
            used.add(match)
    return left


def _explain(decisions: Sequence[MadeDecision], clicks: Sequence[Click]) -> str:
    """Each unpaired decision with the clicks its tab made in the 10 s before it was sent."""
    lines = []
    for d in decisions:
        lines.append(f"{d}:")
        lines += [f"    {c.clicked_s - d.sent_s:+.2f} s {c}" for c in clicks
                  if c.tab == d.tab and -10.0 <= c.clicked_s - d.sent_s <= 0.5]
    return "\n".join(lines)


def _tab_of(operator: str) -> int | None:
    """The client id in a console operator label ``console:<session>/tab<id>``, or None (not a console tab)."""
    head, _, tab = operator.rpartition("/tab")
    return int(tab) if head.startswith("console:") and tab.isdigit() else None


def _stored_decisions(store, session_id: int) -> list[MadeDecision]:
    made = []
    for step in range(store.session(session_id).n_steps):
        for d in store.step(session_id, step).decisions:
            tab = _tab_of(d.operator)
            if tab is not None and d.kind in ("approve", "skip"):
                assert d.sent_s is not None and d.payload["on_screen_s"] >= MIN_DWELL_S, d
                made.append(MadeDecision(tab, d.kind, (d.payload["gate_id"], d.payload["revision"]), d.sent_s))
    return made


def _audited_decisions(loop) -> list[MadeDecision]:
    made = []
    for entry in loop.command_log():
        if isinstance(entry.command, Decide) and entry.result.accepted:
            d = entry.command.decision
            tab = _tab_of(d.operator)
            if tab is not None and d.kind in ("approve", "skip"):
                made.append(MadeDecision(tab, d.kind, (d.gate_id, d.revision), d.sent_s))
    return made


def test_the_pairing_reports_a_decision_no_click_explains() -> None:
    shown = Click(3, "Approve", (4, 0), None, True, 100.0)
    right = MadeDecision(3, "approve", (4, 0), 100.2)
    assert unpaired([right], [shown]) == []
    for wrong in (MadeDecision(3, "approve", (5, 0), 100.2),  # another proposal than the page showed
                  MadeDecision(3, "approve", (4, 1), 100.2),  # another revision
                  MadeDecision(4, "approve", (4, 0), 100.2),  # another tab
                  MadeDecision(3, "skip", (4, 0), 100.2),  # another button
                  MadeDecision(3, "approve", (4, 0), 99.0)):  # sent before the click
        assert unpaired([wrong], [shown]) == [wrong]
    for click in (Click(3, "Approve", (4, 0), 2, True, 100.0),  # the tab showed stored step 2
                  Click(3, "Approve", (4, 0), None, False, 100.0),  # the button was disabled
                  Click(3, "Approve", None, None, True, 100.0)):  # no proposal on the page
        assert unpaired([right], [click]) == [right]
    assert unpaired([right, right], [shown]) == [right]  # one click explains one decision


class _Tabs:
    """The operator tabs of the run, each known by its page and its client id (a reload makes a new one)."""

    def __init__(self, console, browser) -> None:
        self.console = console
        self.browser = browser
        self.tabs: list[tuple[Any, int]] = []

    def _new_client(self, known: set[int]) -> int:
        def arrived() -> list[int]:
            new = [tab for tab in set(self.console.gate.operator_ids) - known if self.console.operator_panel(tab)]
            return [max(new)] if new else []  # the newest client (ids count up from 0)
        return wait_until(arrived, what="the tab's operator panel")[0]

    def open(self) -> None:
        """A tab of its own browser profile, logged in with the operator URL."""
        known = set(self.console.server.get_clients()) | {tab for _, tab in self.tabs}
        page = self.browser.new_context(viewport={"width": 800, "height": 560}).new_page()
        page.goto(self.console.url)
        visible(page.get_by_role("button", name="Approve"), "the operator panel")
        self.tabs.append((page, self._new_client(known)))

    def reload(self, i: int) -> None:
        page, old = self.tabs[i]
        known = set(self.console.server.get_clients()) | {tab for _, tab in self.tabs}
        page.reload()
        visible(page.get_by_role("button", name="Approve"), "the reloaded operator panel")
        self.tabs[i] = (page, self._new_client(known | {old}))


def _click(page, tab: int, button: str) -> Click:
    clicked_s = time.time()
    state = page.evaluate(CLICK, button)
    proposal = None if state["proposal"] is None else (int(state["proposal"][0]), int(state["proposal"][1]))
    return Click(tab, button, proposal, state["stored"], bool(state["enabled"]), clicked_s)


def _when_ready(page, button: str) -> None:
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_function(READY, arg=button, timeout=READY_TIMEOUT_MS, polling=100)
    except PlaywrightTimeout:
        pass  # the loop is busy: the click goes to a disabled button, as a hurried one would


@pytest.mark.parametrize("actions", [60, pytest.param(300, marks=pytest.mark.slow)], ids=lambda n: f"{n}-actions")
def test_random_clicks_decide_only_what_the_clicking_tab_showed(tmp_path, tiny_scene, untrained_ensemble, browser,
                                                                actions):
    """``actions`` seeded random actions over two operator tabs (the full 300 of issue 22 under ``-m slow``,
    about 6 minutes on 2 busy cores; 60 in the default suite): every stored decision has a click that
    explains it, made on a tab that showed that live proposal long enough."""
    store = SessionStore(tmp_path / "s.db")
    settings = LoopSettings(mode="supervised", max_steps=80, mc_samples=30, plane_samples=100, seed=SEED,
                            confirm_empty_incisions=True)
    loop = simulated_loop(tiny_scene, 3, settings, store=store, classifier=untrained_ensemble)
    rng = random.Random(SEED)
    clicks: list[Click] = []
    started = time.monotonic()
    with _serving(loop, store, browser, min_dwell_s=MIN_DWELL_S) as (controller, browser):
        console = controller.console
        tabs = _Tabs(console, browser)
        tabs.open()
        tabs.open()
        plan = rng.choices(list(WEIGHTS), weights=list(WEIGHTS.values()), k=actions)
        for action in plan:
            i = rng.randrange(len(tabs.tabs))
            page, tab = tabs.tabs[i]
            if action == "reload":
                tabs.reload(i)
                continue
            if action.endswith("when ready"):
                _when_ready(page, BUTTONS[action])
            clicks.append(_click(page, tab, BUTTONS[action]))
        run_s = time.monotonic() - started
        enabled = [c for c in clicks if c.enabled and c.button in KIND_OF_BUTTON]
        print(f"{len(plan)} actions ({sum(a == 'reload' for a in plan)} reloads) in {run_s:.1f} s; "
              f"{len(enabled)} enabled Approve/Skip clicks, {len(_audited_decisions(loop))} decisions taken over "
              f"{loop.step_index} steps; {sum(c.stored is not None for c in clicks)} clicks in a stepped-back tab")

        # The pairing must see a decision no click made: the console handed an Approve that no page sent, of
        # a revision no page showed before (an edit handed on the same way), from a live tab that has shown it
        # long enough (so the loop takes it; the step then waits at its incision gate: the store never has it).
        page, tab = tabs.tabs[0]
        console.show_live(tab)  # (not a click: nothing to pair)
        controller.on_command(oc.Resume(client_id=tab, step=loop.step_index))  # (no decision: nothing to pair)
        wait_until(lambda: loop.pending()[0] is not None and not loop.paused, what="a gate open, not paused")
        if loop.pending()[0] == "incision":  # this phase needs the step decided: wait until the tab may decide it
            wait_until(lambda: console.on_screen(tab).proposal_id == _pid(loop)
                       and console.on_screen(tab).on_screen_s >= MIN_DWELL_S, what="the incision gate shown in tab 0")
            page.wait_for_function(READY, arg="Approve", timeout=FINAL_READY_TIMEOUT_MS, polling=100)
            clicks.append(_click(page, tab, "Approve"))
        wait_until(lambda: loop.pending()[0] == "retraction" and console.on_screen(tab).proposal_id == _pid(loop),
                   what="a retraction gate drawn in tab 0")
        other = (loop.pending()[1].q_star_index + 1) % len(loop.query_points)
        controller.on_command(oc.PickQueryPoint(client_id=tab, step=loop.step_index, index=other, gate="retraction",
                                                edit=True, proposal_id=_pid(loop)))
        wait_until(lambda: console.on_screen(tab).proposal_id == _pid(loop) and _pid(loop)[1] >= 1
                   and console.on_screen(tab).on_screen_s >= MIN_DWELL_S, what="the edited retraction in tab 0")
        forged = _pid(loop)
        controller.on_command(oc.Approve(client_id=tab, step=loop.step_index, gate="retraction", proposal_id=forged,
                                         session=console.gate.session(tab).label))  # as the tab's own would be
        audited = _audited_decisions(loop)
        stored = _stored_decisions(store, loop.session_id)
    print(f"{len(stored)} decisions stored over {store.session(loop.session_id).n_steps} steps")
    caught = unpaired(audited, clicks)
    assert [(d.tab, d.kind, d.proposal) for d in caught] == [(tab, "approve", forged)], _explain(caught, clicks)
    assert unpaired(stored, clicks) == [], _explain(unpaired(stored, clicks), clicks)  # ... and none stored
    assert len(stored) >= actions // 15 and store.session(loop.session_id).n_steps >= actions // 60  # it decided, often
    assert any(c.stored is not None for c in clicks)  # step-through was exercised
