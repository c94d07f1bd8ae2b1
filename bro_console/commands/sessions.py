"""``bro-console sessions``: list, show and export the runs recorded in a session store file, or migrate one.

A session file may come from another lab, so ``list``, ``show`` and ``export`` open it read-only (nothing is
written to or beside it), check its schema first and print its text with control characters escaped; a
file they cannot read is refused with one line and exit code 2 (issue 24). ``migrate`` is the only action
that writes to the file, after a backup.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import time
from typing import Any

import numpy as np

from bro_console.cli import UsageError
from bro_console.untrusted import printable

HELP = "List, show, export or migrate recorded sessions (SQLite session store)."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    listing = actions.add_parser("list", help="one line per session")
    listing.add_argument("db", help="session store file, e.g. runs/s.db")
    listing.add_argument("--json", action="store_true", help="one JSON object per session")
    show = actions.add_parser("show", help="a session's settings and its steps table")
    show.add_argument("db", help="session store file")
    show.add_argument("session", help="session id, or 'last'")
    show.add_argument("--json", action="store_true", help="one JSON object: the session and its steps")
    export = actions.add_parser("export", help="write session.json and step_NNNN.npz/.json into a folder, or one "
                                               "MCAP file (--format mcap) to open in Foxglove/Lichtblick")
    export.add_argument("db", help="session store file")
    export.add_argument("session", help="session id, or 'last'")
    export.add_argument("out", nargs="?", help="output folder (must not exist or be empty) or .mcap file")
    export.add_argument("--out", dest="out_option", metavar="OUT", help="the output, as an option")
    export.add_argument("--format", choices=("folder", "mcap"), default="folder",
                        help="folder: JSON + npz per step (default); mcap: one MCAP file with Foxglove schemas")
    export.add_argument("--json", action="store_true", help="print the written paths as JSON")
    migrate = actions.add_parser("migrate", help="upgrade a file of an older schema in place, after copying it "
                                                 "to DB.v<old>.bak")
    migrate.add_argument("db", help="session store file")


def _session_id(store: Any, text: str) -> int:
    if text == "last":
        sessions = store.sessions()
        if not sessions:
            raise UsageError(f"{store.path} holds no sessions")
        return sessions[-1].id
    try:
        session_id = int(text)
    except ValueError:
        raise UsageError(f"session {text}: expected an integer id or 'last'") from None
    try:
        store.session(session_id)
    except LookupError as error:
        raise UsageError(str(error)) from error
    return session_id


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _list(store: Any, as_json: bool) -> None:
    from bro_console.store.session_store import session_json

    for stored in store.sessions():
        if as_json:
            print(json.dumps(session_json(stored)))
        else:
            created = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(stored.info.created_s))
            info = stored.info
            print(f"{stored.id:>4}  {created}Z  {printable(info.scene):<10} seed={info.seed:<6} "
                  f"{printable(info.robot_backend):<6} steps={stored.n_steps:<3} "
                  f"code={printable(info.code_version)}@{printable((info.git_commit or '?')[:12])}")


def _show(store: Any, session_id: int, as_json: bool) -> None:
    from bro_console.store.session_store import session_json

    stored, summaries = store.session(session_id), store.step_summaries(session_id)
    if as_json:
        print(json.dumps({"session": session_json(stored), "steps": [s.to_json() for s in summaries]}))
        return
    info = stored.info
    print(f"session {stored.id}: scene {printable(info.scene)}, seed {info.seed}, "
          f"backend {printable(info.robot_backend)}, code {printable(info.code_version)}@"
          f"{printable(info.git_commit or '?')}")
    print(f"settings: {json.dumps(info.settings, sort_keys=True)}")  # json.dumps escapes control characters
    print(f"{'step':>4} {'q* done':>7} {'exposed':>7} {'discs':>5} {'auprc':>6} {'inc.acc':>7} {'cand':>5} "
          f"{'points':>7} {'seconds':>8} {'MB':>6}  decisions")
    for s in summaries:
        executed = s.details.get("executed_retraction")
        q_star = "-" if not isinstance(executed, dict) else printable(executed.get("q_star"))
        exposed = executed.get("q_star_exposed") if isinstance(executed, dict) else None
        print(f"{s.index:>4} {q_star:>7} "
              f"{'-' if exposed is None else ('yes' if exposed else 'NO'):>7} "
              f"{'-' if s.discs_left is None else s.discs_left:>5} {_fmt(s.auprc):>6} "
              f"{_fmt(s.incision_accuracy):>7} {s.n_candidates:>5} {s.n_points:>7} {s.seconds:>8.2f} "
              f"{s.stored_bytes / 1e6:>6.2f}  {printable(' '.join(s.decisions)) or '-'}")
        for line in _cut_confirmations(s.decision_log):
            print(f"{'':>4} {line}")


def _cut_confirmations(decision_log: tuple[dict[str, Any], ...]) -> list[str]:
    """One line per operator cut confirmation (the cut gate): what was answered, by whom, when, on which
    proposal. The log comes from a file, so every field is checked and printed escaped."""
    lines = []
    for d in decision_log:
        if not isinstance(d, dict) or d.get("gate") != "cut":
            continue
        payload = d.get("payload")
        payload = payload if isinstance(payload, dict) else {}
        time_s = d.get("time_s")
        when = (time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(time_s)) + "Z"
                if isinstance(time_s, (int, float)) and 0 <= time_s < 1e11 else "?")
        answer = "cut made" if d.get("kind") == "approve" else "not cut"
        points = payload.get("incision_indices")
        n_points = len(points) if isinstance(points, list) else "?"
        lines.append(f"{answer} at {n_points} points: confirmed by {printable(d.get('operator', '?'))} "
                     f"at {when} on proposal {printable(payload.get('gate_id', '?'))} "
                     f"rev {printable(payload.get('revision', '?'))}")
    return lines


def _known_poses(info: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(camera_to_scene, scene_from_arm_base) a session implies without storing them: a simulated session's
    camera comes from its scene file as it is now and its arm sits at the generated model's default
    placement; a recording's session row keeps its camera calibration; for other backends both are unknown."""
    if info.robot_backend == "recording":
        camera = info.settings.get("recording", {}).get("camera_to_scene")
        return (None if camera is None else np.asarray(camera, np.float64)), None
    if info.robot_backend != "sim":
        return None, None
    from bro_console.robot.ik import DEFAULT_SCENE_FROM_RCM
    from bro_console.sim.camera import SimCamera
    from bro_console.sim.config import load_scene_config

    try:
        camera = SimCamera.from_config(load_scene_config(info.scene).camera).camera_to_scene
    except ValueError:
        camera = None
    return camera, DEFAULT_SCENE_FROM_RCM


def _export_mcap(store: Any, session_id: int, out: str, as_json: bool) -> int:
    from bro_console.robot.psm_model import JOINT_NAMES
    from bro_console.store.mcap_export import export_mcap

    camera, arm_base = _known_poses(store.session(session_id).info)
    try:
        result = export_mcap(store, session_id, out, camera_to_scene=camera, scene_from_arm_base=arm_base,
                             joint_names=JOINT_NAMES)
    except FileExistsError as error:
        raise UsageError(f"out {out}: exists") from error
    if as_json:
        print(json.dumps({"path": str(result.path), "messages": result.messages, "omitted": list(result.omitted)}))
    else:
        print(f"exported session {session_id} to {result.path}: "
              + ", ".join(f"{topic} {count}" for topic, count in result.messages.items()))
        for reason in result.omitted:
            print(f"omitted {printable(reason)}")
    return 0


_MALFORMED = (ValueError, TypeError, KeyError, IndexError, AttributeError, LookupError, OverflowError,
              sqlite3.DatabaseError)
"""What reading a session file of the wrong content raises (exit 2: the file given is unusable)."""


def _migrate(path: str) -> int:
    from bro_console.store.session_store import SCHEMA_VERSION, migrate_store

    try:
        old, backup = migrate_store(path)
    except (OSError, ValueError) as error:
        raise UsageError(printable(error)) from error
    if backup is None:
        print(f"{path} already has schema version {SCHEMA_VERSION}; nothing written")
    else:
        print(f"migrated {path} from schema version {old} to {SCHEMA_VERSION}; the old file is {backup}")
    return 0


def run(args: argparse.Namespace) -> int:
    from bro_console.store import SessionStore

    if args.action == "migrate":
        return _migrate(args.db)
    try:
        store = SessionStore(args.db, read_only=True)
    except (OSError, ValueError) as error:
        raise UsageError(printable(error)) from error
    try:
        return _act(store, args)
    except UsageError:
        raise
    except FileExistsError as error:
        raise UsageError(printable(error)) from error
    except _MALFORMED as error:
        named = str(error) if str(args.db) in str(error) else f"{args.db}: {error}"
        raise UsageError(printable(named)) from error
    finally:
        store.close()


def _act(store: Any, args: argparse.Namespace) -> int:
    if args.action == "list":
        _list(store, args.json)
        return 0
    session_id = _session_id(store, args.session)
    if args.action == "show":
        _show(store, session_id, args.json)
        return 0
    if (args.out is None) == (args.out_option is None):
        raise UsageError("export: give the output once, as OUT or --out OUT")
    out = args.out if args.out is not None else args.out_option
    if args.format == "mcap":
        return _export_mcap(store, session_id, out, args.json)
    try:
        written = store.export(session_id, out)
    except FileExistsError as error:
        raise UsageError(f"out {out}: exists and is not an empty folder") from error
    if args.json:
        print(json.dumps([str(p) for p in written]))
    else:
        print(f"exported session {session_id} ({len(written)} files) to {out}")
    return 0
