"""Self-contained step-through demos: a stored session recorded as a viser scene file + the static viewer.

``export_demo`` draws every stored step of a session into a headless viser server (the same scene code
as the live console), records the scene messages with viser's scene serializer (one stored step every
``seconds_per_step`` of playback) and writes, into the output folder:

- ``recording.viser``: the recording;
- ``index.html``: viser's prebuilt single-file client (from the installed viser package);
- ``demo.html``: a launcher that opens ``index.html?playbackPath=recording.viser``;
- ``demo.json``: what was exported (session, scene, steps, metrics per step).

The folder plays in any browser from any static file server, no Python needed (browsers refuse to
``fetch`` a recording from ``file://``; e.g. ``npx http-server DIR`` or GitHub Pages).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import viser

from bro_console.console.replay import stored_step_view
from bro_console.console.scene import ConsoleScene, SceneOptions

VIEWER = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
LAUNCHER = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>bro-console demo: {title}</title>
<meta http-equiv="refresh" content="0; url=index.html?playbackPath=recording.viser">
</head><body><p><a href="index.html?playbackPath=recording.viser">Open the {title} demo</a>
(serve this folder with any static file server).</p></body></html>
"""


@dataclass(frozen=True)
class ExportedDemo:
    """Where a demo was written and what it holds."""

    folder: Path
    steps: int
    recording_bytes: int


def export_demo(store_path: str | Path, out_dir: str | Path, session_id: int | None = None,
                seconds_per_step: float = 2.0) -> ExportedDemo:
    """Write the step-through demo of a stored simulated session (see the module docstring).

    Raises:
        ValueError: the file holds no such session, it has no steps, or it is not a simulated session.
    """
    from bro_console.loop.settings import LoopSettings
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection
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
    sim = SimulatedDissection.sample(load_scene_config(stored.info.scene), int(stored.info.settings["scene_seed"]))
    acquisition = LoopSettings.from_json(stored.info.settings["loop"]).acquisition
    query_points = stored.info.query_points
    if query_points is None:
        raise ValueError(f"session {stored.id} has no query points; it cannot be drawn")

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        scene = ConsoleScene(server, options=SceneOptions(environment_map=None))
        serializer = server.get_scene_serializer()
        metrics = []
        for index in range(len(replay)):
            record = replay.seek(index)
            scene.draw(stored_step_view(record, query_points, sim, acquisition, len(replay)))
            serializer.insert_sleep(seconds_per_step)
            metrics.append({"step": record.index, "auprc": record.metrics.auprc,
                            "discs_left": record.metrics.discs_left,
                            "incision_candidates": int(len(record.proposal.incision_indices))})
        recording = serializer.serialize()
    finally:
        server.stop()

    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "recording.viser").write_bytes(recording)
    shutil.copyfile(VIEWER, folder / "index.html")
    title = f"{stored.info.scene} seed {stored.info.settings['scene_seed']}"
    (folder / "demo.html").write_text(LAUNCHER.format(title=title))
    (folder / "demo.json").write_text(json.dumps(
        {"scene": stored.info.scene, "scene_seed": stored.info.settings["scene_seed"], "session": stored.id,
         "acquisition": acquisition, "seconds_per_step": seconds_per_step, "steps": metrics}, indent=1))
    return ExportedDemo(folder, len(replay), len(recording))
