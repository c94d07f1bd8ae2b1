"""``bro-console sim``: simulate one retraction of a sampled scene and draw it (rest, retracted, camera
view, cloud, labels), or print its numbers as JSON."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from bro_console.cli import SEED, UsageError, real
from bro_console.commands.run import scene_config
from bro_console.core.retraction import RetractionPlane, plan_retraction

if TYPE_CHECKING:
    from bro_console.sim.mesh import TetMesh

HELP = "simulate one retraction of a random tissue scene; write a picture and/or print JSON"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", default="box", help="preset name (box, cylinder, ellipsoid) or a .toml path")
    parser.add_argument("--seed", type=SEED, default=0, help="scene seed (non-negative)")
    parser.add_argument(
        "--plane",
        default=None,
        help="retraction plane 'a,b,c' (lifted side a x + b y >= c, metres); default: planned for a random q*",
    )
    parser.add_argument("--angle-deg", type=real(above=0.0, maximum=180.0), default=90.0,
                        help="retraction angle in degrees, in (0, 180] (default 90)")
    parser.add_argument("--out", type=Path, default=None, help="PNG to write")
    parser.add_argument("--json", action="store_true", help="print one JSON object with the run's numbers")


def _parse_plane(text: str) -> RetractionPlane:
    try:
        a, b, c = (float(v) for v in text.split(","))
        return RetractionPlane.from_coefficients(a, b, c)
    except ValueError as err:
        raise UsageError(f"--plane {text}: expected 'a,b,c' (finite numbers, a and b not both zero)") from err


def _check_lifts_tissue(text: str, plane: RetractionPlane, mesh: TetMesh) -> None:
    """UsageError naming ``--plane`` if the plane lifts no node of the tissue's top surface."""
    from bro_console.sim.mechanics import top_surface_nodes

    top = mesh.nodes[top_surface_nodes(mesh)]
    if not np.any(plane.signed_distance(top) >= 0.0):
        low, high = top[:, :2].min(axis=0), top[:, :2].max(axis=0)
        raise UsageError(f"--plane {text}: lifts no tissue (a x + b y >= c holds nowhere on it; the tissue spans "
                         f"x {low[0]:.3f}..{high[0]:.3f} m, y {low[1]:.3f}..{high[1]:.3f} m)")


def run(args: argparse.Namespace) -> int:
    from bro_console.sim.dissection import SimulatedDissection
    from bro_console.sim.labels import label_counts

    config = scene_config(args)
    plane = None if args.plane is None else _parse_plane(args.plane)
    sim = SimulatedDissection.sample(config, args.seed)
    if plane is not None:
        _check_lifts_tissue(args.plane, plane, sim.scene.mesh)
    rng = np.random.default_rng([args.seed, 2])
    under = sim.scene.in_footprint(sim.query_points)
    if plane is None:
        q_star = int(rng.choice(np.flatnonzero(under)))
        plane = plan_retraction(sim.query_points, sim.truth().astype(np.float64), q_star, rng=rng).plane
    else:
        lifted = np.flatnonzero(under & plane.lifted(sim.query_points))
        q_star = int(rng.choice(lifted)) if lifted.size else None  # type: ignore[assignment]
    rest_surface = (sim.positions.copy(), sim.scene.mesh.surface_faces())
    result = sim.retract(plane, np.deg2rad(args.angle_deg))
    frame = sim.observe()
    cloud = sim.camera.cloud(frame)
    visible = sim.visible()
    labels = sim.labels()
    summary = {
        "scene": config.name,
        "seed": args.seed,
        "tets": sim.scene.mesh.n_tets,
        "discs": len(sim.scene.discs),
        "seconds": round(result.seconds, 4),
        "inverted_elements": result.inverted_elements,
        "residual": result.residual_n,
        "max_pin_drift_m": result.max_pin_drift_m,
        "q_star_visible": None if q_star is None else bool(visible[q_star]),
        "cloud_points": int(cloud.shape[0]),
        "label_counts": dict(zip(("not_attached", "attached", "occluded"), label_counts(labels))),
    }
    if args.out is not None:
        from bro_console.sim.picture import draw_retraction

        draw_retraction(args.out, sim, rest_surface, result, frame, cloud, labels, q_star, summary)
    if args.json:
        print(json.dumps(summary))
    elif args.out is None:
        print(json.dumps(summary, indent=2))
    return 0
