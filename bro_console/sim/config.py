"""Scene configuration: tissue-parameter distributions (paper Table I), camera, query grid, mesh, solver.

A scene is described by a TOML file (presets in ``scenes/``: ``box.toml``, ``cylinder.toml``,
``ellipsoid.toml``). Loading is strict: an unknown section or key, a value of the wrong type or a value
outside its range raises ``ValueError`` naming the key (``"camera.width: ..."``). Keys that a file leaves
out take the defaults below (those of the BOX preset).

Units: metres, pascals, kilograms, seconds, degrees only where the name says ``_deg``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

PRIMITIVES = ("box", "cylinder", "ellipsoid")
SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"


def _range(lo: float, hi: float, *, length: int | None = None) -> dict[str, Any]:
    return {"range": (lo, hi), "length": length}


@dataclass(frozen=True)
class TissueConfig:
    """Distributions of the tissue primitive (paper Table I).

    Young's modulus ~ N(mean, std^2) truncated below at ``youngs_modulus_min_pa``; length (BOX: each
    side of the footprint; CYLINDER, ELLIPSOID: the diameter) ~ U(length_range_m); thickness ~
    U(thickness_range_m); ELLIPSOID only: the narrowed horizontal axis is ``aspect`` times the other,
    aspect ~ U(aspect_range).
    """

    primitive: str = field(default="box", metadata={"choices": PRIMITIVES})
    youngs_modulus_mean_pa: float = field(default=1000.0, metadata=_range(10.0, 1e7))
    youngs_modulus_std_pa: float = field(default=200.0, metadata=_range(0.0, 1e7))
    youngs_modulus_min_pa: float = field(default=200.0, metadata=_range(1.0, 1e7))
    poisson_ratio: float = field(default=0.45, metadata=_range(0.0, 0.499))
    density_kg_m3: float = field(default=1000.0, metadata=_range(1.0, 1e5))
    length_range_m: tuple[float, float] = field(default=(0.075, 0.15), metadata=_range(0.01, 1.0, length=2))
    thickness_range_m: tuple[float, float] = field(default=(0.01, 0.015), metadata=_range(0.001, 0.2, length=2))
    aspect_range: tuple[float, float] = field(default=(0.5, 1.0), metadata=_range(0.1, 1.0, length=2))


@dataclass(frozen=True)
class DiscConfig:
    """Attachment discs: count ~ U{count_min..count_max}; each disc's attachment points are the
    ``points_per_disc`` query points nearest its centre (paper Table I note)."""

    count_min: int = field(default=1, metadata=_range(1, 100))
    count_max: int = field(default=10, metadata=_range(1, 100))
    points_per_disc: int = field(default=15, metadata=_range(1, 500))


@dataclass(frozen=True)
class MeshConfig:
    """Tetrahedral mesh resolution: the generator aims at about ``target_tets`` tetrahedra."""

    target_tets: int = field(default=500, metadata=_range(24, 50000))


@dataclass(frozen=True)
class QueryConfig:
    """Query grid on the resection surface z = 0: spacing and margin around the tissue footprint."""

    spacing_m: float = field(default=0.005, metadata=_range(0.001, 0.05))
    margin_m: float = field(default=0.01, metadata=_range(0.0, 0.1))


@dataclass(frozen=True)
class CameraConfig:
    """A fixed D405-like depth camera (depth FOV about 87 x 58 deg, 7-50 cm range) looking down at an
    angle onto the tissue. ``eye_m``/``target_m``: scene frame; ``up`` is the scene +y axis."""

    width: int = field(default=320, metadata=_range(16, 4096))
    height: int = field(default=240, metadata=_range(16, 4096))
    vertical_fov_deg: float = field(default=58.0, metadata=_range(5.0, 150.0))
    eye_m: tuple[float, float, float] = field(default=(0.0, -0.1, 0.25), metadata=_range(-2.0, 2.0, length=3))
    target_m: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), metadata=_range(-2.0, 2.0, length=3))
    min_depth_m: float = field(default=0.07, metadata=_range(0.0, 10.0))
    max_depth_m: float = field(default=0.5, metadata=_range(0.01, 10.0))


@dataclass(frozen=True)
class MechanicsConfig:
    """Retraction mechanics and solver settings.

    The grasp is the band of top-surface nodes whose signed distance from the fold line is within
    max(``grasp_band_m``, ``grasp_band_fraction`` x the lifted extent) of the lifted side's far edge; the
    fold line lies ``fold_setback_thicknesses`` tissue thicknesses behind the plane's line on the
    non-lifted side (see :mod:`bro_console.sim.mechanics`).
    """

    gravity_m_s2: float = field(default=9.81, metadata=_range(0.0, 100.0))
    load_steps: int = field(default=10, metadata=_range(1, 1000))
    max_newton_iterations: int = field(default=50, metadata=_range(1, 10000))
    tolerance_n: float = field(default=1e-5, metadata=_range(1e-14, 1.0))
    grasp_band_m: float = field(default=0.01, metadata=_range(0.0005, 0.5))
    grasp_band_fraction: float = field(default=0.5, metadata=_range(0.0, 1.0))
    fold_setback_thicknesses: float = field(default=1.0, metadata=_range(0.0, 5.0))
    contact_stiffness_n_m: float = field(default=1e4, metadata=_range(0.0, 1e9))


@dataclass(frozen=True)
class SceneConfig:
    """Everything needed to sample and simulate one scene."""

    name: str = "box"
    tissue: TissueConfig = TissueConfig()
    discs: DiscConfig = DiscConfig()
    mesh: MeshConfig = MeshConfig()
    query: QueryConfig = QueryConfig()
    camera: CameraConfig = CameraConfig()
    mechanics: MechanicsConfig = MechanicsConfig()

    def __post_init__(self) -> None:
        t, d, c = self.tissue, self.discs, self.camera
        for key, (lo, hi) in (
            ("tissue.length_range_m", t.length_range_m),
            ("tissue.thickness_range_m", t.thickness_range_m),
            ("tissue.aspect_range", t.aspect_range),
        ):
            if lo > hi:
                raise ValueError(f"{key}: lower bound {lo} exceeds upper bound {hi}")
        if d.count_min > d.count_max:
            raise ValueError(f"discs.count_min: {d.count_min} exceeds discs.count_max {d.count_max}")
        if c.min_depth_m >= c.max_depth_m:
            raise ValueError(f"camera.min_depth_m: {c.min_depth_m} must be below camera.max_depth_m")
        if math.dist(c.eye_m, c.target_m) < 1e-3:
            raise ValueError("camera.eye_m: must differ from camera.target_m")


_SECTIONS: dict[str, type] = {
    "tissue": TissueConfig,
    "discs": DiscConfig,
    "mesh": MeshConfig,
    "query": QueryConfig,
    "camera": CameraConfig,
    "mechanics": MechanicsConfig,
}


def _check_number(key: str, value: Any, kind: type, bounds: tuple[float, float]) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{key}: expected a number, got {value!r}")
    if kind is int and not isinstance(value, int):
        raise ValueError(f"{key}: expected an integer, got {value!r}")
    if not math.isfinite(value) or not bounds[0] <= value <= bounds[1]:
        raise ValueError(f"{key}: {value!r} is outside the allowed range [{bounds[0]}, {bounds[1]}]")
    return kind(value)


def _section(cls: type, table: Any, prefix: str) -> Any:
    if not isinstance(table, dict):
        raise ValueError(f"{prefix}: expected a table, got {table!r}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ValueError(f"{prefix}.{unknown[0]}: unknown key (allowed: {', '.join(known)})")
    values: dict[str, Any] = {}
    for name, value in table.items():
        key, meta = f"{prefix}.{name}", known[name].metadata
        if "choices" in meta:
            if value not in meta["choices"]:
                raise ValueError(f"{key}: {value!r} is not one of {', '.join(meta['choices'])}")
            values[name] = value
            continue
        length = meta["length"]
        if length is None:
            kind = int if isinstance(known[name].default, int) else float
            values[name] = _check_number(key, value, kind, meta["range"])
        else:
            if not isinstance(value, list) or len(value) != length:
                raise ValueError(f"{key}: expected a list of {length} numbers, got {value!r}")
            values[name] = tuple(_check_number(key, v, float, meta["range"]) for v in value)
    return cls(**values)


def scene_config_from_dict(data: dict[str, Any], *, name: str = "custom") -> SceneConfig:
    """Build a :class:`SceneConfig` from a parsed TOML document, strictly (see module docstring)."""
    unknown = sorted(set(data) - set(_SECTIONS))
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown section (allowed: {', '.join(_SECTIONS)})")
    sections = {key: _section(cls, data.get(key, {}), key) for key, cls in _SECTIONS.items()}
    return SceneConfig(name=name, **sections)


def load_scene_config(name_or_path: str | Path) -> SceneConfig:
    """Load a scene preset by name (``"box"``, ``"cylinder"``, ``"ellipsoid"``) or from a TOML file path.

    Raises:
        ValueError: unknown preset name, missing file, invalid TOML, or an invalid key/value (the message
            names the key).
    """
    text = str(name_or_path)
    path = Path(text)
    if not (text.endswith(".toml") or path.is_file()):
        presets = sorted(p.stem for p in SCENES_DIR.glob("*.toml"))
        if text not in presets:
            raise ValueError(f"scene: unknown scene {text!r} (presets: {', '.join(presets)}; or a .toml path)")
        path = SCENES_DIR / f"{text}.toml"
    if not path.is_file():
        raise ValueError(f"scene: no such scene file {str(path)!r}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"scene: {path} is not valid TOML: {err}") from err
    return scene_config_from_dict(data, name=path.stem)
