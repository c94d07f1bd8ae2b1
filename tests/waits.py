"""Waiting in tests: every wait polls what the test needs, with a deadline that fails naming what did not happen.

No test sleeps a fixed time. A test waits for the loop's state, the store, a future or the page; a check that
something did *not* happen waits for a later thing that proves the first would have happened by then (the
refusal shown, the command in the loop's audit trail) and then asserts.

pytest puts ``tests/`` on ``sys.path`` (it imports ``tests/conftest.py`` in its default "prepend" mode), so any test
module can ``from waits import ...``.
"""

from __future__ import annotations

import io
import queue
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")
POLL_S = 0.02
BROWSER_TIMEOUT_S = 90.0  # deadlines only bound a failure: generous for a busy 2-core machine


def wait_until(predicate: Callable[[], T], timeout_s: float = 60.0, what: str = "the condition",
               poll_s: float = POLL_S) -> T:
    """Poll ``predicate`` every ``poll_s`` until it returns something true and return that; AssertionError
    naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


def taken_until(source: queue.Queue, last: Callable[[Any], bool], what: str, timeout_s: float = 20.0) -> list:
    """Take items from ``source`` in order until one for which ``last`` holds; all of them, that one last.

    A queue is first in, first out: what was put before the awaited item (by an earlier action) is in the list.
    """
    taken: list = []

    def arrived() -> bool:
        while not source.empty():
            taken.append(source.get_nowait())
            if last(taken[-1]):
                return True
        return False

    wait_until(arrived, timeout_s, what)
    return taken


def visible(locator: Any, what: str, timeout_s: float = BROWSER_TIMEOUT_S) -> Any:
    """The first *visible* element of a Playwright ``locator``, once there is one.

    viser keeps hidden copies of panel text in the DOM (folded tabs, closed notifications), so ``.first`` on a
    text locator can name an element that never shows; this filters on visibility before taking one.
    """
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    shown = locator.filter(visible=True).first
    try:
        shown.wait_for(state="visible", timeout=timeout_s * 1000.0)
    except PlaywrightTimeout:
        hidden = locator.count()
        raise AssertionError(f"{what} did not appear on the page within {timeout_s:g} s ({hidden} hidden "
                             f"element(s) match)") from None
    return shown


def visible_text(page: Any, text: Any, timeout_s: float = BROWSER_TIMEOUT_S, exact: bool = False) -> Any:
    """The first visible element of ``page`` whose text holds ``text`` (a string or a compiled regex)."""
    return visible(page.get_by_text(text, exact=exact), f"the text {text!r}", timeout_s)


def visible_count(page: Any, text: str, exact: bool = False) -> int:
    """How many elements showing ``text`` are visible now (hidden copies in viser's DOM do not count)."""
    return int(page.get_by_text(text, exact=exact).filter(visible=True).count())


def screenshot(page: Any) -> np.ndarray:
    """The page as an (H, W, 3) int16 RGB array."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(np.int16)


def distinct_colours(image: np.ndarray) -> int:
    """Number of distinct RGB colours in ``image`` (a blank or half-drawn canvas has few)."""
    return len(np.unique(image.reshape(-1, 3), axis=0))


def wait_drawn(capture: Callable[[], np.ndarray], drawn: Callable[[np.ndarray], bool], what: str,
               timeout_s: float = BROWSER_TIMEOUT_S) -> np.ndarray:
    """Capture frames (a screenshot, a viser render) until ``drawn`` holds for one and return it.

    Software WebGL draws its first frames late on a loaded machine: a render taken at once may be blank.
    """
    frames: list[np.ndarray] = []

    def ready() -> bool:
        frames.append(capture())
        del frames[:-1]
        return drawn(frames[-1])

    wait_until(ready, timeout_s, what, poll_s=0.2)
    return frames[-1]


def close_contexts(browser: Any) -> None:
    """Close every context (tab, profile) a test opened in the module's Playwright ``browser``."""
    for context in list(browser.contexts):
        context.close()
