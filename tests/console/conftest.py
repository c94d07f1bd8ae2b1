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


class Chromium:
    """The module's browser: every context it opens has the :data:`ACTION_TIMEOUT_MS` deadlines."""

    def __init__(self, browser: Any) -> None:
        self.browser = browser

    def new_context(self, **options: Any) -> Any:
        context = self.browser.new_context(**options)
        context.set_default_timeout(ACTION_TIMEOUT_MS)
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

