"""Every command fails clearly (issue 14): a wrong input gives exit code 2 and one stderr line
``bro-console <command>: ...`` with no traceback, and changes no file; every option is read by its code
(honoured, or refused where it does not apply); ``--weights`` really is the classifier used, and the
session row names it; a closed pipe ends quietly; ``export`` prints no server banner."""

from __future__ import annotations

import argparse
import ast
import hashlib
import importlib
import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bro_console.cli import build_parser, command_modules, command_of, main, options_of, parser_actions, subcommands
from bro_console.store import SessionStore

TINY = str(Path(__file__).parent / "loop" / "tiny_box.toml")
GLOBAL_DESTS = {"help", "debug", "version", "command"}
COMMANDS = {name.replace("_", "-") for name in command_modules()}


def _tiny_ensemble(seeds: list[int]):
    """A small untrained ensemble, nothing like the shipped one (2 members, narrow layers)."""
    from bro_console.perception.ensemble import AttachmentEnsemble
    from bro_console.perception.model import AttachmentNet, ModelConfig

    return AttachmentEnsemble(AttachmentNet(ModelConfig(point_channels=(8, 16, 32), head_channels=(16, 8)), seeds))


class RecordingNamespace(argparse.Namespace):
    """A Namespace that remembers which attributes the command read."""

    def __init__(self) -> None:
        super().__init__()
        object.__setattr__(self, "read", set())

    def __getattribute__(self, name: str):
        if not name.startswith("__") and name != "read":
            object.__getattribute__(self, "read").add(name)
        return object.__getattribute__(self, name)


def _run_recorded(argv: list[str]) -> tuple[int, set[str], set[str]]:
    """Run a command's ``run`` on a recording namespace: (exit code, dests it read, dests it has)."""
    args = build_parser().parse_args(argv, namespace=RecordingNamespace())
    args.read.clear()
    code = command_of(args)(args)
    dests = {d for d in options_of(args) if d not in GLOBAL_DESTS}
    return code, {d for d in args.read if d in dests}, dests


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """A folder with ``other.pt`` (a tiny ensemble), ``bad.pt`` (not an ensemble), ``s.db`` (one step of the
    tiny scene run with ``--weights other.pt``, through a recording namespace: see the tests) and ``data``."""
    folder = tmp_path_factory.mktemp("cli")
    _tiny_ensemble([5, 6]).save(folder / "other.pt")
    (folder / "bad.pt").write_text("not an ensemble")
    (folder / "data").mkdir()
    code, read, dests = _run_recorded(["run", "--scene", TINY, "--seed", "3", "--steps", "1", "--json",
                                       "--session", str(folder / "s.db"), "--weights", str(folder / "other.pt")])
    assert code in (0, 1)
    (folder / "run_reads.txt").write_text(f"{sorted(dests - read)}")
    return folder


# ---- the table: every subcommand, the inputs, one bad value for every numeric option -----------

BAD_NUMBERS = {
    "run": {"--seed": "-1", "--eps": "-1", "--gamma": "0", "--prior-variance": "0", "--em-iterations": "0",
            "--em-tol": "0", "--noise-std": "-0.5", "--steps": "0", "--resume": "0"},
    "serve": {"--seed": "18446744073709551616", "--eps": "nan", "--gamma": "-3", "--prior-variance": "inf",
              "--em-iterations": "1.5", "--em-tol": "-1", "--noise-std": "nan", "--steps": "-2",
              "--replay-session": "0", "--port": "99999", "--min-dwell": "-0.5", "--stall-steps": "0"},
    "sim": {"--seed": "-3", "--angle-deg": "181"},
    "datagen": {"--n": "0", "--seed": "x", "--retractions": "0", "--workers": "0", "--points": "0"},
    "demo-core": {"--grid": "2", "--steps": "0", "--members": "0", "--seed": "-1"},
    "dvrk-emulator": {"--rate": "0", "--max-speed": "-0.1", "--jaw-speed": "nan"},
    "calibrate": {"--max-rms-mm": "0", "--inlier-threshold-mm": "-1", "--marker-radius-mm": "nan", "--settle": "-1",
                  "--seed": "-2", "--wrong-detections": "0.9", "--depth-noise-mm": "-0.1", "--max-speed": "1"},
    "export": {"--session": "0"},
    "experiment": {"--trials": "0", "--steps": "0", "--seed": "-1", "--mc-samples": "1", "--em-iterations": "0",
                   "--plane-samples": "0", "--workers": "0", "--untrained-members": "0", "--time-budget-s": "-1",
                   "--max-candidates": "0"},
    "train": {"--members": "0", "--epochs": "0", "--lr": "0", "--lr-step-epochs": "0", "--lr-gamma": "-1",
              "--attached-weight": "0", "--batch-size": "0", "--queries-per-scene": "-1", "--seed": "-1",
              "--threads": "0"},
}
"""One out-of-range value for every numeric option of every command."""

REQUIRED = {"calibrate": ["--robot", "dvrk-emulator", "--out", "{dir}/c.json"],
            "datagen": ["--scene", TINY, "--n", "1", "--out", "{dir}/data_out"], "export": ["{dir}/s.db", "--out", "{dir}/demo"],
            "train": ["--data", "{dir}/data", "--out", "{dir}/model"]}
"""What each command needs besides the option under test."""

CASES = [
    # the list
    ("run", "--weights", "{dir}/missing.pt", "--scene", TINY, "--session", "{dir}/new.db"),
    ("serve", "--weights", "{dir}/missing.pt", "--scene", TINY, "--session", "{dir}/new.db"),
    ("experiment", "--weights", "{dir}/missing.pt", "--scenes", TINY, "--out", "{dir}/results"),
    ("run", "--weights", "{dir}/bad.pt", "--scene", TINY, "--session", "{dir}/new.db"),
    ("serve", "--weights", "{dir}/bad.pt", "--scene", TINY),
    ("experiment", "--weights", "{dir}/bad.pt", "--scenes", TINY, "--out", "{dir}/results"),
    ("sim", "--scene", TINY, "--plane", "1,0,5", "--out", "{dir}/p.png"),
    ("sim", "--plane", "1,2"),
    ("sim", "--plane", "0,0,1"),
    ("serve", "--port", "99999", "--scene", TINY),
    ("serve", "--port", "-1"),
    ("serve", "--port", "{busy}", "--scene", TINY, "--session", "{dir}/new.db"),
    ("run", "--steps", "0", "--session", "{dir}/new.db"),
    ("sessions", "show", "{dir}/s.db", "9"),
    ("sessions", "show", "{dir}/missing.db", "last"),
    ("sessions", "list", "{dir}/missing.db"),
    ("sessions", "export", "{dir}/s.db", "first", "{dir}/exported"),
    ("sessions", "export", "{dir}/s.db", "1", "{dir}/data"),  # data/ is not empty
    ("sessions",),
    ("run", "--scene", "sphere", "--session", "{dir}/new.db"),
    ("serve", "--scene", "sphere"),
    ("sim", "--scene", "sphere"),
    ("datagen", "--scene", "sphere", "--n", "1", "--out", "{dir}/data_out"),
    ("serve", "--robot", "dvrk", "--session", "{dir}/new.db"),
    ("calibrate", "--robot", "dvrk", "--out", "{dir}/c.json", "--accept-plane"),  # no camera
    ("calibrate", "--robot", "dvrk-emulator", "--realsense", "--out", "{dir}/c.json", "--accept-plane"),
    ("calibrate", "--robot", "dvrk", "--recorded", "{dir}/data", "--scene", "box", "--out", "{dir}/c.json"),
    ("calibrate", "--robot", "dvrk-emulator", "--out", "{dir}/missing/c.json", "--accept-plane"),
    ("calibrate", "--robot", "dvrk-emulator", "--out", "{dir}/c.json"),  # no terminal: needs --accept-plane
    ("calibrate", "--robot", "dvrk-emulator", "--out", "{dir}/c.json", "--marker-offset-mm", "1,2"),
    ("serve", "--robot", "dvrk", "--camera-calibration", "{dir}/missing.npy"),
    ("export", "{dir}/missing.db", "--out", "{dir}/demo"),
    ("export", "{dir}/s.db", "--session", "9", "--out", "{dir}/demo"),
    # options that do not apply are refused, not ignored
    ("run", "--session", "{dir}/s.db", "--resume", "1", "--scene", "cylinder"),
    ("run", "--session", "{dir}/s.db", "--resume", "1", "--weights", "{dir}/other.pt"),
    ("run", "--session", "{dir}/s.db", "--resume", "9"),
    ("run", "--session", "{dir}/missing.db", "--resume", "1"),
    ("run", "--resume", "1"),
    ("run", "--acq", "random", "--eps", "1"),
    ("run", "--noise-std", "1", "--scene", TINY),
    ("serve", "--replay", "{dir}/s.db", "--weights", "{dir}/other.pt"),
    ("serve", "--replay", "{dir}/missing.db"),
    ("serve", "--replay", "{dir}/s.db", "--replay-session", "9"),
    ("serve", "--replay-session", "1", "--scene", TINY),
    ("serve", "--arm", "PSM2", "--scene", TINY),
    ("serve", "--robot", "dvrk-emulator", "--weights", "{dir}/missing.pt"),  # checked before ROS starts
    ("serve", "--robot", "dvrk", "--recorded", "{dir}/data", "--scene", "cylinder"),
    ("serve", "--robot", "dvrk", "--recorded", "{dir}/data", "--camera-serial", "123"),
    ("serve", "--robot", "dvrk", "--recorded", "{dir}/data", "--session", "{dir}/new.db"),
    ("datagen", "--scene", TINY, "--n", "1", "--out", "{dir}/data_out", "--ray-address", "auto", "--workers", "2"),
    ("experiment", "--compare", "{dir}/a", "{dir}/b", "--trials", "3"),
    ("experiment", "--untrained-members", "2", "--weights", "{dir}/other.pt", "--out", "{dir}/results"),
    ("experiment", "--ray-address", "auto", "--workers", "2", "--out", "{dir}/results"),
    ("train", "--data", "{dir}/data", "--out", "{dir}/model", "--preset", "huge"),
    ("train", "--data", "{dir}/data", "--out", "{dir}/model", "--device", "abacus"),
    ("train", "--data", "{dir}/missing", "--out", "{dir}/model"),
    ("nonsense",),
] + [
    (command, *REQUIRED.get(command, []), flag, value)
    for command, options in BAD_NUMBERS.items() for flag, value in options.items()
]


def _snapshot(folder: Path) -> dict[str, object]:
    """Every file and folder under ``folder``; a session file by its sessions (id, steps, settings)."""
    found: dict[str, object] = {}
    for path in sorted(folder.rglob("*")):
        if path.name.endswith(("-wal", "-shm")):
            continue
        name = str(path.relative_to(folder))
        if path.suffix == ".db":
            store = SessionStore(path, create=False)
            found[name] = [(s.id, s.n_steps, s.info.settings) for s in store.sessions()]
            store.close()
        elif path.is_file():
            found[name] = hashlib.sha256(path.read_bytes()).hexdigest()
        else:
            found[name] = "folder"
    return found


@pytest.fixture
def busy_port():
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        yield listener.getsockname()[1]


@pytest.mark.parametrize("case", CASES, ids=[" ".join(c).replace(TINY, "tiny") for c in CASES])
def test_a_wrong_input_is_one_line_exit_2_and_writes_nothing(case, workspace, tmp_path, busy_port, capsys,
                                                              monkeypatch):
    for name in ("s.db", "other.pt", "bad.pt"):
        shutil.copy(workspace / name, tmp_path / name)
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "keep.txt").write_text("not empty")
    monkeypatch.chdir(tmp_path)
    argv = [a.format(dir=tmp_path, busy=busy_port) for a in case]
    before = _snapshot(tmp_path)
    code = main(argv)
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    command = argv[0] if argv[0] in COMMANDS else None
    assert re.match(rf"bro-console {command}( \w+)?: " if command else "bro-console: ", lines[0]), err
    assert "Traceback" not in err
    if len(case) > 2 and BAD_NUMBERS.get(case[0], {}).get(case[-2]) == case[-1]:  # a bad number
        assert case[-2] in lines[0] and repr(case[-1]) in lines[0], "the message names the flag and repeats the value"
    assert _snapshot(tmp_path) == before


def test_the_table_has_a_bad_value_for_every_numeric_option():
    """A numeric option added without a checked type, or without a row in BAD_NUMBERS, fails here."""
    parser = build_parser()
    for command, command_parser in subcommands(parser).items():
        for action in parser_actions(command_parser):
            kind = getattr(action.type, "__name__", None)
            assert action.type not in (int, float), f"{command} {action.option_strings}: use cli.integer / cli.real"
            if kind in ("integer", "number") and action.option_strings:
                assert action.option_strings[0] in BAD_NUMBERS.get(command, {}), (command, action.option_strings)


def test_debug_shows_the_traceback(capsys, monkeypatch):
    assert main(["run", "--scene", "sphere", "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.splitlines()[-1].startswith("bro-console run: --scene sphere: ")
    monkeypatch.setenv("BRO_CONSOLE_DEBUG", "1")
    assert main(["sim", "--scene", "sphere"]) == 2
    assert "Traceback" in capsys.readouterr().err


# ---- every option is read by its command's code ------------------------------------------------------

def _args_reads(module_name: str) -> set[str]:
    """Attributes read off ``args`` in a command module and in the command modules it imports."""
    reads: set[str] = set()
    todo, seen = [module_name], set()
    while todo:
        name = todo.pop()
        seen.add(name)
        tree = ast.parse(Path(str(importlib.import_module(name).__file__)).read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "args":
                reads.add(node.attr)
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("bro_console.commands."):
                if node.module not in seen:
                    todo.append(node.module)
    return reads


def _dests(parser: argparse.ArgumentParser) -> set[str]:
    found = {a.dest for a in parser_actions(parser) if a.dest not in GLOBAL_DESTS and not a.dest.startswith("_")}
    return found | {d for child in subcommands(parser).values() for d in _dests(child)}


@pytest.mark.parametrize("module", command_modules())
def test_every_option_is_read_by_its_command(module):
    """An option that its command's code never reads is silently ignored (as --weights was)."""
    parser = argparse.ArgumentParser()
    importlib.import_module(f"bro_console.commands.{module}").add_arguments(parser)
    unread = _dests(parser) - _args_reads(f"bro_console.commands.{module}")
    assert not unread, f"{module} never reads {sorted(unread)}"


def test_a_run_reads_every_option_and_a_resume_refuses_or_reads_them(workspace):
    assert (workspace / "run_reads.txt").read_text() == "[]", "options the run never read"
    code, read, dests = _run_recorded(["run", "--session", str(workspace / "s.db"), "--resume", "1", "--json"])
    assert code == 0
    assert read == dests


# ---- --weights is what the loop uses, and the session row says so -----------------------------------

def test_run_weights_is_the_classifier_used_and_the_row_names_it(workspace):
    from bro_console.perception.ensemble import AttachmentEnsemble

    store = SessionStore(workspace / "s.db", create=False)
    (session,) = store.sessions()
    (step,) = store.steps(session.id)
    query_points = np.asarray(session.info.query_points)
    other = AttachmentEnsemble.load(workspace / "other.pt")
    np.testing.assert_allclose(step.probabilities, other.predict_proba(step.cloud, query_points), atol=1e-6)
    shipped = AttachmentEnsemble.load().predict_proba(step.cloud, query_points)
    assert step.probabilities.shape != shipped.shape or not np.allclose(step.probabilities, shipped)
    digest = hashlib.sha256((workspace / "other.pt").read_bytes()).hexdigest()
    assert session.info.settings["weights"] == {"path": str((workspace / "other.pt").resolve()), "sha256": digest}


def test_a_session_is_resumed_only_with_the_weights_it_recorded(tmp_path, capsys):
    _tiny_ensemble([1, 2]).save(tmp_path / "w.pt")
    db = str(tmp_path / "s.db")
    assert main(["run", "--scene", TINY, "--steps", "2", "--session", db, "--weights", str(tmp_path / "w.pt"),
                 "--json"]) in (0, 1)
    _tiny_ensemble([3, 4]).save(tmp_path / "w.pt")  # same shape, other weights
    capsys.readouterr()
    assert main(["run", "--session", db, "--resume", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bro-console run: --resume 1: ") and "w.pt" in err and "changed" in err


# ---- ports, pipes, banners ---------------------------------------------------------------------------

def test_serve_port_0_prints_the_port_it_bound(tmp_path):
    process = subprocess.run(
        [sys.executable, "-m", "bro_console.cli", "serve", "--scene", TINY, "--steps", "1", "--mode", "autonomous",
         "--exit-when-done", "--port", "0"], capture_output=True, text=True, timeout=300,
        env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert process.returncode == 0, process.stderr
    (url,) = [line for line in process.stdout.splitlines() if line.startswith("bro-console operator URL")]
    port = int(re.search(r"http://127\.0\.0\.1:(\d+)/", url).group(1))
    assert 0 < port <= 65535
    banner = re.search(r"HTTP\s+\S+\s+http://127\.0\.0\.1:(\d+)", process.stdout)  # viser's own, if printed
    assert banner is None or int(banner.group(1)) == port


def test_output_to_a_closed_pipe_ends_quietly(workspace):
    read_end, write_end = os.pipe()
    os.close(read_end)  # like `| head` that has already exited
    try:
        process = subprocess.run([sys.executable, "-m", "bro_console.cli", "sessions", "show", str(workspace / "s.db"),
                                  "last"], stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write_end)
    assert (process.returncode, process.stderr) == (0, "")


def test_export_is_quiet_unless_verbose(workspace, tmp_path, capsys):
    assert main(["export", str(workspace / "s.db"), "--out", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("wrote 1 steps") and len(out.splitlines()) == 1 and "viser" not in out
