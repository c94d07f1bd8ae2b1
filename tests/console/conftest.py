"""One headless Chromium per test module: Debian's (SwiftShader WebGL), driven by Playwright.

Module-scoped, not session-scoped: while Playwright's sync API runs, ``asyncio.run`` cannot be called in the
same thread, and the raw-client tests (test_console_access.py) use it; a module's browser is closed before
the next module runs. Each test opens contexts of its own (a fresh profile each) and closes them
(``waits.close_contexts``).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

CHROMIUM = "/usr/bin/chromium"  # Debian's; never `playwright install`
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


ACTION_TIMEOUT_MS = 90_000
"""Playwright's deadline for every action and wait of a page (its default, 30 s, is short for a page load of
viser under software WebGL on a busy 2-core machine); it bounds a failure, never a pass."""


IDLE_REDRAW_S = 5.0
"""How often an idle tab of the test browser redraws its 3D view (viser's client: once a second)."""

RENDER_PIXEL_RATIO = 0.5
"""The test browser's 3D view renders at this many pixels per CSS pixel (viser's own ``?fixedDpr=``)."""

LIGHTER_SOFTWARE_RENDERING = """(() => {
  window.__broIdleRedrawsStretched = 0;
  window.__broPixelRatioAsked = 0;
  const every = window.setInterval;
  window.setInterval = function (handler, timeout, ...rest) {
    if (timeout === 1000 && typeof handler === "function" && /^\\(\\)=>\\w+\\(\\)$/.test(handler.toString())) {
      window.__broIdleRedrawsStretched += 1;
      timeout = %d;
    }
    return every.call(window, handler, timeout, ...rest);
  };
  const get = URLSearchParams.prototype.get;
  URLSearchParams.prototype.get = function (name) {
    const value = get.call(this, name);
    if (name !== "fixedDpr" || value !== null) return value;
    window.__broPixelRatioAsked += 1;
    return "%s";
  };
})();""" % (round(IDLE_REDRAW_S * 1000), RENDER_PIXEL_RATIO)
"""Run in every page of the test browser before viser's own script: software WebGL made cheap enough that the
tabs of a test do not starve the loop and each other on a 2-core machine.

Under software WebGL (SwiftShader) a frame of the console's 3D view costs about 0.2 s of CPU at 1100 x 720, and
viser's client draws one on every change and, besides, once a second (``setInterval(() => invalidate(), 1000)``,
a safety net), so an idle operator tab took 0.33 of a core. This script

- stretches that one interval to :data:`IDLE_REDRAW_S` (every redraw viser asks for on a change still happens
  at once), and
- answers viser's own ``fixedDpr`` URL setting with :data:`RENDER_PIXEL_RATIO` when the URL has none (the URL
  itself is unchanged), so the 3D view is drawn on a quarter of the pixels and scaled up; the page's text and
  controls are not affected.

Measured on one idle operator tab: 0.33 core without it, 0.04 with it. ``window.__broIdleRedrawsStretched``
and ``window.__broPixelRatioAsked`` count what it changed: ``test_console_browser`` asserts that both still
find viser's code (after a viser upgrade the suite would otherwise silently be slow again)."""


class Chromium:
    """The module's browser: every context it opens has the :data:`ACTION_TIMEOUT_MS` deadlines and runs
    :data:`LIGHTER_SOFTWARE_RENDERING` in its pages."""

    def __init__(self, browser: Any) -> None:
        self.browser = browser

    def new_context(self, **options: Any) -> Any:
        context = self.browser.new_context(**options)
        context.set_default_timeout(ACTION_TIMEOUT_MS)
        context.add_init_script(LIGHTER_SOFTWARE_RENDERING)
        return context

    def new_page(self, **options: Any) -> Any:
        return self.new_context(**options).new_page()

    @property
    def contexts(self) -> list[Any]:
        return list(self.browser.contexts)


@pytest.fixture(scope="module")
def browser() -> Iterator[Chromium]:
    pytest.importorskip("playwright")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield Chromium(chromium)
        finally:
            chromium.close()

