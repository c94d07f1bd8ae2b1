"""``bro-console export``: a stored session becomes a static demo that plays in Chromium without Python.

The recording is decoded here the way viser's player reads it (zstd, msgpack, binary placeholders) and its
messages replayed into a scene tree per second of the timeline, so the tests assert on what a viewer sees at
each step without a browser: one cloud (this step's), the step's caption, the legend.
"""

from __future__ import annotations

import functools
import http.server
import json
import threading
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
import zstandard
from waits import close_contexts, distinct_colours, screenshot, wait_drawn, wait_until

from bro_console.cli import main
from bro_console.console.demo_scene import CAPTION_NODE, LEGEND_ROOT, LEGEND_TEXT, cloud_stride
from bro_console.loop.settings import LoopSettings
from bro_console.loop.simulation import simulated_loop
from bro_console.store import Replay, SessionStore

TINY_SCENE = Path(__file__).parents[1] / "loop" / "tiny_box.toml"


@pytest.fixture(scope="module")
def exported(tmp_path_factory, untrained_ensemble) -> Path:
    """A folder holding ``s.db`` (three steps of the tiny scene) and ``demo/``, its export."""
    folder = tmp_path_factory.mktemp("export")
    store = SessionStore(folder / "s.db")
    loop = simulated_loop(str(TINY_SCENE), 3, LoopSettings(max_steps=3, mc_samples=50, plane_samples=100), store=store,
                          classifier=untrained_ensemble)
    loop.run()
    loop.events.close()
    assert main(["export", str(folder / "s.db"), "--out", str(folder / "demo")]) == 0
    return folder


def _decode(recording: bytes) -> dict[str, Any]:
    """A ``.viser`` file as viser's player reads it: placeholders replaced by numpy arrays."""
    inner = zstandard.ZstdDecompressor().decompress(recording[8:],
                                                    max_output_size=int.from_bytes(recording[:8], "little"))
    length = int.from_bytes(inner[:8], "little")
    data = msgspec.msgpack.decode(inner[8:8 + length])
    offsets, offset = [], 8 + length
    for size in data["binaryBufferLengths"]:
        offset += (8 - offset % 8) % 8
        offsets.append(offset)
        offset += size

    def resolve(value: Any) -> Any:
        if isinstance(value, dict) and "__binary_index" in value:
            i = value["__binary_index"]
            return np.frombuffer(inner[offsets[i]:offsets[i] + data["binaryBufferLengths"][i]], value["dtype"])
        if isinstance(value, dict):
            return {k: resolve(v) for k, v in value.items()}
        if isinstance(value, list):
            return [resolve(v) for v in value]
        return value

    data["messages"] = [(t, resolve(m)) for t, m in data["messages"]]
    return data


def _scene_at(messages: list[tuple[float, dict[str, Any]]], t: float) -> dict[str, dict[str, Any]]:
    """The scene tree after every message up to time ``t``: name -> {"type", "props", "visible"}."""
    nodes: dict[str, dict[str, Any]] = {}
    for when, m in messages:
        if when > t:
            break
        name = m.get("name")
        if "props" in m and name is not None:
            nodes[name] = {"type": m["type"], "props": dict(m["props"]), "visible": True}
        elif m["type"] == "SceneNodeUpdateMessage" and name in nodes:
            nodes[name]["props"].update(m["updates"])
        elif m["type"] == "SetSceneNodeVisibilityMessage" and name in nodes:
            nodes[name]["visible"] = m["visible"]
        elif m["type"] == "RemoveSceneNodeMessage":
            nodes.pop(name, None)
    return nodes


def test_each_second_of_the_timeline_is_one_step_with_its_caption_and_only_its_cloud(exported):
    store = SessionStore(exported / "s.db", create=False)
    replay = Replay(store, store.sessions()[-1].id)
    recording = _decode((exported / "demo" / "recording.viser").read_bytes())
    meta = json.loads((exported / "demo" / "demo.json").read_text())
    assert recording["durationSeconds"] == len(replay) == 3 and meta["seconds_per_step"] == 1.0
    assert sorted({t for t, _ in recording["messages"]}) == [0.0, 1.0, 2.0]
    for k in range(len(replay)):
        nodes = _scene_at(recording["messages"], k + 0.5)
        caption = nodes[CAPTION_NODE]
        assert caption["visible"] and caption["props"]["text"].startswith(f"step {k} of 2\n")
        assert caption["props"]["text"] == meta["steps"][k]["caption"]
        clouds = [name for name, node in nodes.items() if node["type"] == "PointCloudMessage" and node["visible"]
                  and not name.startswith(LEGEND_ROOT) and "candidate" not in name]
        record_cloud = replay.seek(k).cloud
        assert len(clouds) == (1 if len(record_cloud) else 0), clouds
        if clouds:
            shown = nodes[clouds[0]]["props"]["points"].reshape(-1, 3)
            np.testing.assert_allclose(shown, record_cloud[::cloud_stride(len(record_cloud))], atol=1e-6)


def test_the_legend_names_every_glyph_and_shows_the_colour_bar(exported):
    recording = _decode((exported / "demo" / "recording.viser").read_bytes())
    for k in range(3):
        nodes = _scene_at(recording["messages"], k + 0.5)
        legend = {name: node for name, node in nodes.items() if name.startswith(LEGEND_ROOT) and node["visible"]}
        for entry, text in LEGEND_TEXT.items():
            assert legend[f"{LEGEND_ROOT}/{entry}/text"]["props"]["text"] == text
            assert f"{LEGEND_ROOT}/{entry}/glyph" in legend
    colours = {entry: tuple(int(c) for c in nodes[f"{LEGEND_ROOT}/{entry}/glyph"]["props"]["colors"][:3])
               for entry in ("incision_candidates", "observed_cloud")}
    assert colours == {"incision_candidates": (255, 0, 255), "observed_cloud": (110, 110, 110)}
    assert "q*" in LEGEND_TEXT["acquisition_point"] and "0 to 1" in LEGEND_TEXT["heat_map"]
    assert nodes[f"{LEGEND_ROOT}/heat_map/glyph"]["type"] == "ImageMessage"


def test_the_demo_page_says_how_to_read_the_timeline(exported):
    page = (exported / "demo" / "demo.html").read_text()
    assert "second k is step k" in page and 'src="index.html?playbackPath=recording.viser"' in page


class _Handler(http.server.SimpleHTTPRequestHandler):
    requested: list[str] = []

    def log_message(self, *args) -> None:
        _Handler.requested.append(self.path)


def test_export_writes_a_demo_that_plays_statically(exported, browser):
    out = exported / "demo"
    meta = json.loads((out / "demo.json").read_text())
    assert [s["step"] for s in meta["steps"]] == [0, 1, 2]
    assert (out / "recording.viser").stat().st_size > 1000 and (out / "index.html").is_file()

    handler = functools.partial(_Handler, directory=str(out))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        page = browser.new_page(viewport={"width": 900, "height": 600})
        page.goto(f"http://127.0.0.1:{server.server_address[1]}/demo.html")
        wait_until(lambda: "/recording.viser" in _Handler.requested, 60, "the page to load the recording")
        image = wait_drawn(lambda: screenshot(page), lambda image: distinct_colours(image) > 200,
                           "the demo page to draw the recording")
    finally:
        close_contexts(browser)
        server.shutdown()
    assert distinct_colours(image) > 200, "the demo page stayed blank"


def test_export_refuses_a_missing_session(tmp_path, capsys):
    SessionStore(tmp_path / "empty.db")
    assert main(["export", str(tmp_path / "empty.db"), "--out", str(tmp_path / "x")]) == 2
    assert "holds no session" in capsys.readouterr().err
