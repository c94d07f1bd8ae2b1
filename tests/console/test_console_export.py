"""``bro-console export``: a stored session becomes a static demo that plays in Chromium without Python."""

from __future__ import annotations

import functools
import http.server
import io
import json
import threading
import time

import numpy as np
import pytest

from bro_console.cli import main
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.store import SessionStore

pytest.importorskip("playwright")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


class _Handler(http.server.SimpleHTTPRequestHandler):
    requested: list[str] = []

    def log_message(self, *args) -> None:
        _Handler.requested.append(self.path)


def test_export_writes_a_demo_that_plays_statically(tmp_path, tiny_scene, untrained_ensemble):
    from PIL import Image
    from playwright.sync_api import sync_playwright

    store = SessionStore(tmp_path / "s.db")
    loop = simulated_loop(tiny_scene, 3, LoopSettings(max_steps=2, mc_samples=50, plane_samples=100), store=store,
                          classifier=untrained_ensemble)
    loop.run()
    loop.events.close()
    out = tmp_path / "demo"
    assert main(["export", str(tmp_path / "s.db"), "--out", str(out)]) == 0
    meta = json.loads((out / "demo.json").read_text())
    assert [s["step"] for s in meta["steps"]] == [0, 1]
    assert (out / "recording.viser").stat().st_size > 1000 and (out / "index.html").is_file()

    handler = functools.partial(_Handler, directory=str(out))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS, headless=True)
            page = browser.new_page(viewport={"width": 900, "height": 600})
            page.goto(f"http://127.0.0.1:{server.server_address[1]}/demo.html")
            deadline = time.monotonic() + 60
            image = np.zeros((1, 1, 3))
            while time.monotonic() < deadline:
                time.sleep(1.0)
                image = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(float)
                if "/recording.viser" in _Handler.requested and len(np.unique(image.reshape(-1, 3), axis=0)) > 200:
                    break
            browser.close()
    finally:
        server.shutdown()
    assert "/recording.viser" in _Handler.requested
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200, "the demo page stayed blank"


def test_export_refuses_a_missing_session(tmp_path, capsys):
    SessionStore(tmp_path / "empty.db")
    assert main(["export", str(tmp_path / "empty.db"), "--out", str(tmp_path / "x")]) == 2
    assert "holds no session" in capsys.readouterr().err
