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


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    pytest.importorskip("playwright")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield chromium
        finally:
            chromium.close()

