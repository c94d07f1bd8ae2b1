"""Layers only point down: core <- camera/sim <- perception/robot <- store/registration <- loop <-
console/experiments <- commands (issue 10). The store is an adapter like the robot drivers: the loop may use it, it never
uses the loop (both use the record types at the bottom). Every import of every module is checked,
including imports inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "bro_console"

LAYERS: dict[str, int] = {
    "__init__": 0, "records": 0, "provenance": 0, "untrusted": 0, "core": 0,
    "camera": 1, "sim": 1,
    "perception": 2, "robot": 2,
    "store": 3, "registration": 3,
    "loop": 4,
    "console": 5, "experiments": 5,
    "commands": 6, "cli": 6,
}
"""Layer of each top-level module or package of bro_console; a module may import its own layer and below."""


def _part(module: str) -> str:
    """The top-level part of a dotted bro_console module name ("bro_console.loop.engine" -> "loop")."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def imported_names(source: str) -> list[str]:
    """Every bro_console module (and ``module.name``) that ``source`` imports, inside functions too."""
    names: list[str] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names += [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
    return [n for n in names if n.split(".")[0] == "bro_console" and n != "bro_console"]


def upward_imports(source: str, module: str) -> list[str]:
    """Every import in ``source`` (the text of bro_console module ``module``) of a higher layer."""
    own = LAYERS[_part(module)]
    found = []
    for name in imported_names(source):
        part = _part(name)
        if part in LAYERS and LAYERS[part] > own:
            found.append(f"{module} (layer {own}) imports {name} (layer {LAYERS[part]})")
    return sorted(set(found))


def _modules() -> list[tuple[str, Path]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(relative.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out.append((".".join(parts), path))
    return out


def test_every_top_level_part_has_a_layer():
    parts = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir() if p.suffix == ".py" or (p / "__init__.py").exists()}
    assert parts <= set(LAYERS), f"give these a layer in LAYERS: {sorted(parts - set(LAYERS))}"


def test_no_module_imports_a_higher_layer():
    violations = [v for module, path in _modules() for v in upward_imports(path.read_text(), module)]
    assert violations == []


def test_the_console_reaches_the_robot_and_the_simulator_only_through_the_loop_port():
    """bro_console/console imports nothing from robot/ or sim/ (the loop port, loop/port.py, is its one way to
    the arm and the world), and the controller nothing of the loop's engine but its decision timeout."""
    found = [f"{module} imports {name}" for module, path in _modules() if module.startswith("bro_console.console")
             for name in imported_names(path.read_text()) if _part(name) in ("robot", "sim")]
    assert found == []
    controller = imported_names((PACKAGE / "console" / "controller.py").read_text())
    assert {n for n in controller if n.startswith("bro_console.loop.engine")} <= {
        "bro_console.loop.engine", "bro_console.loop.engine.DECISION_TIMEOUT_S"}


def test_mypy_forbids_explicit_any_across_the_port():
    """Every module of the loop and the console is checked with ``disallow_any_explicit`` (pyproject.toml): no
    dict[str, Any] or bare ndarray crosses between the loop and the console."""
    import tomllib

    config = tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["tool"]["mypy"]
    strict = [m for o in config.get("overrides", []) if o.get("disallow_any_explicit") for m in o["module"]]

    def checked(module: str) -> bool:  # mypy's patterns: "a.b" is that module, "a.b.*" it and its submodules
        return any(module == p or (p.endswith(".*") and (module == p[:-2] or module.startswith(p[:-1])))
                   for p in strict)

    assert checked("bro_console.loop.port") and not checked("bro_console.robot.dvrk")
    unchecked = [m for m, _ in _modules() if _part(m) in ("loop", "console") and not checked(m)]
    assert unchecked == []


@pytest.mark.parametrize("source, module", [
    ("from bro_console.loop.engine import DissectionLoop", "bro_console.robot.sim_driver"),
    ("def f():\n    from bro_console.console.observed_world import ObservedWorld", "bro_console.loop.real_dvrk"),
    ("import bro_console.loop.settings", "bro_console.store.session_store"),
    ("from bro_console.sim import scene", "bro_console.core.sbhm"),
])
def test_an_upward_import_is_caught(source, module):
    assert upward_imports(source, module)


def test_downward_and_sideways_imports_pass():
    assert upward_imports("from bro_console.core.sbhm import SBHM\nfrom bro_console.sim import scene",
                          "bro_console.camera.frames") == []
    assert upward_imports("import numpy as np\nfrom bro_console.records import StepRecord",
                          "bro_console.store.codec") == []
