"""``bro-console sim``: simulate one retraction of a sampled scene and draw it (rest, retracted, camera
view, cloud, labels), or print its numbers as JSON."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bro_console.core.retraction import RetractionPlane, plan_retraction

HELP = "simulate one retraction of a random tissue scene; write a picture and/or print JSON"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", default="box", help="preset name (box, cylinder, ellipsoid) or a .toml path")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (non-negative)")
    parser.add_argument(
        "--plane",
        default=None,
        help="retraction plane 'a,b,c' (lifted side a x + b y >= c, metres); default: planned for a random q*",
    )
    parser.add_argument("--angle-deg", type=float, default=90.0, help="retraction angle in degrees")
    parser.add_argument("--out", type=Path, default=None, help="PNG to write")
    parser.add_argument("--json", action="store_true", help="print one JSON object with the run's numbers")


def _parse_plane(text: str) -> RetractionPlane:
    try:
        a, b, c = (float(v) for v in text.split(","))
        return RetractionPlane.from_coefficients(a, b, c)
    except ValueError as err:
        raise ValueError(f"--plane: expected 'a,b,c' with (a, b) not zero, got {text!r}") from err


def run(args: argparse.Namespace) -> int:
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection
    from bro_console.sim.labels import label_counts

    try:
        config = load_scene_config(args.scene)
        plane = None if args.plane is None else _parse_plane(args.plane)
        sim = SimulatedDissection.sample(config, args.seed)
    except ValueError as err:
        print(f"bro-console sim: {err}", file=sys.stderr)
        return 2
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
