"""Self-contained step-through demos: a stored session recorded as a viser scene file + the static viewer.

``export_demo`` draws every stored step of a session into a headless viser server (the console's scene
code, wrapped by :class:`~bro_console.console.demo_scene.DemoScene` with a step caption and a legend),
records the scene messages with viser's scene serializer and writes, into the output folder:

- ``recording.viser``: the recording;
- ``index.html``: viser's prebuilt single-file client (from the installed viser package);
- ``demo.html``: a page that says how to read the timeline and plays ``index.html?playbackPath=recording.viser``
  in a frame;
- ``demo.json``: what was exported (session, scene, steps, metrics and caption per step).

The static player has a time slider, no step slider, so every stored step is one segment of exactly
:data:`SECONDS_PER_STEP` = 1 s: second k of the timeline (k <= t < k + 1) is step k, and the caption above the
tissue names it. Each step replaces the one observed-cloud node's points, so a step shows its own cloud only.

The folder plays in any browser from any static file server, no Python needed (browsers refuse to
``fetch`` a recording from ``file://``, so ``demo.html`` opened from disk says how to serve it instead of
showing a blank player; e.g. ``python3 -m http.server``, ``npx http-server DIR`` or GitHub Pages).
"""

from __future__ import annotations

import html
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import viser

from bro_console.console.demo_scene import DemoScene
from bro_console.console.replay import stored_step_view
from bro_console.console.wording import counted, decision_sentence
from bro_console.records import StepRecord

VIEWER = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
SECONDS_PER_STEP = 1.0
LAUNCHER = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>bro-console demo: {title}</title>
<style>html, body {{ margin: 0; height: 100%; font-family: sans-serif; }}
body {{ display: flex; flex-direction: column; }} p {{ margin: 0.4em 0.8em; }}
iframe {{ flex: 1; border: 0; width: 100%; }}
#from-disk {{ margin: 1.5em auto; max-width: 44em; padding: 1em 1.4em; border: 2px solid #c62828;
  border-radius: 6px; line-height: 1.45; }}</style>
</head><body><p><b>{title}</b>, {steps}. The time slider at the bottom counts steps: second k is step k
(0 to {last}; each step lasts exactly 1 s, use the speed menu to slow down, or type a step number into the time
field). The caption above the tissue names the step and its status; the legend right of it names every glyph.
<a href="index.html?playbackPath=recording.viser">Open the player alone</a>
(serve this folder with any static file server).</p>
<div id="from-disk" hidden><b>This demo cannot play from a file opened on disk.</b> Browsers do not let a page
opened from disk (an address starting with <code>file://</code>) load its recording, so the player would stay
blank. Serve the folder that holds this page instead and open it over http, for example:
<pre>cd path/to/this/folder
python3 -m http.server 8000</pre>
then open <a href="http://localhost:8000/demo.html">http://localhost:8000/demo.html</a>
(any static file server works, e.g. <code>npx http-server</code>, or GitHub Pages).</div>
<iframe src="index.html?playbackPath=recording.viser" title="{title} demo"></iframe>
<script>
if (location.protocol === "file:") {{
  document.getElementById("from-disk").hidden = false;
  document.querySelector("iframe").remove();
}}
</script></body></html>
"""
"""``demo.html``: the reading notes and the player in a frame; opened from disk (``file://``, where the player
cannot load its recording) it says how to serve the folder instead of showing a blank frame."""


@dataclass(frozen=True)
class ExportedDemo:
    """Where a demo was written and what it holds."""

    folder: Path
    steps: int
    recording_bytes: int


def launcher(title: str, steps: int) -> str:
    """The text of ``demo.html`` for a demo called ``title`` of ``steps`` steps."""
    return LAUNCHER.format(title=html.escape(title), steps=counted(steps, "step"), last=steps - 1)


def step_caption(record: StepRecord, n_steps: int) -> str:
    """The caption of a stored step: its number, its decisions (who decided, without session ids) and its
    metrics, one line each.

    Args:
        record: the stored step.  n_steps: steps in the session.
    """
    decisions = ", ".join(decision_sentence(d.gate, d.kind, d.operator) for d in record.decisions) or "no decisions"
    m = record.metrics
    return (f"step {record.index} of {n_steps - 1}\n{decisions}\n"
            f"AUPRC {m.auprc:.3f}, discs left {m.discs_left}, "
            f"incision candidates {len(record.proposal.incision_indices)}")


def export_demo(store_path: str | Path, out_dir: str | Path, session_id: int | None = None) -> ExportedDemo:
    """Write the step-through demo of a stored simulated session (see the module docstring).

    Raises:
        ValueError: the file holds no such session, it has no steps, or it is not a simulated session.
    """
    from bro_console.loop.settings import LoopSettings
    from bro_console.loop.scene_surface import stored_session_surface
    from bro_console.store import Replay, SessionStore

    if not VIEWER.is_file():
        raise ValueError(f"the installed viser has no prebuilt client at {VIEWER}")
    store = SessionStore(store_path, create=False)
    sessions = store.sessions()
    if not sessions:
        raise ValueError(f"{store_path} holds no session")
    stored = store.session(sessions[-1].id if session_id is None else session_id)
    if "scene_seed" not in stored.info.settings:
        raise ValueError(f"session {stored.id} is not a simulated session: there is no tissue to draw")
    replay = Replay(store, stored.id)
    if len(replay) == 0:
        raise ValueError(f"session {stored.id} has no steps")
    scene_surface = stored_session_surface(stored.info.scene, int(stored.info.settings["scene_seed"]))
    acquisition = LoopSettings.from_json(stored.info.settings["loop"]).acquisition
    query_points = stored.info.query_points
    if query_points is None:
        raise ValueError(f"session {stored.id} has no query points; it cannot be drawn")

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = DemoScene(server)
        serializer = server.get_scene_serializer()
        metrics = []
        for index in range(len(replay)):
            record = replay.seek(index)
            caption = step_caption(record, len(replay))
            scene.draw(stored_step_view(record, query_points, scene_surface, acquisition, len(replay)), caption)
            serializer.insert_sleep(SECONDS_PER_STEP)
            metrics.append({"step": record.index, "auprc": record.metrics.auprc,
                            "discs_left": record.metrics.discs_left,
                            "incision_candidates": int(len(record.proposal.incision_indices)),
                            "caption": caption})
        recording = serializer.serialize()
    finally:
        server.stop()

    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "recording.viser").write_bytes(recording)
    shutil.copyfile(VIEWER, folder / "index.html")
    title = f"{stored.info.scene} seed {stored.info.settings['scene_seed']}"
    (folder / "demo.html").write_text(launcher(title, len(replay)))
    (folder / "demo.json").write_text(json.dumps(
        {"scene": stored.info.scene, "scene_seed": stored.info.settings["scene_seed"], "session": stored.id,
         "acquisition": acquisition, "seconds_per_step": SECONDS_PER_STEP, "steps": metrics}, indent=1))
    return ExportedDemo(folder, len(replay), len(recording))
