"""Simulator benchmark: seconds per retraction of our quasi-static solver at about 500 and 2,000 tets for
each primitive, and the same retraction in pybullet's FEM soft body (500 tets) in the same run.

    python benchmarks/bench_sim.py [--seed 3] [--repeats 3] [--pybullet-seconds 2.5]

Retraction: plane y >= 0 (normal (0, 1), offset 0), 90 degrees, the scene's discs pinned, gravity on.
Ours: median wall time of ``repeats`` retractions after one warm-up (numba compilation), load-stepped.
pybullet (DIRECT mode, SPEC section 7's stable settings: dt 1/240, NeoHookean damping 0.05): the mesh is
written as a .vtk, disc nodes are anchored to the world, the grasped nodes to a collision-free rigid body
driven along the same arc by a fixed constraint over 1.5 s, then 1 s to settle. Reported: its wall time,
the ratio to ours at the same mesh, inverted tets, and the node-wise distance between its end state and
ours (mean / max, mm) plus its grasp error (how far its grasped nodes are from the commanded pose).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bro_console.core.retraction import RetractionPlane
from bro_console.sim.config import PRIMITIVES, load_scene_config
from bro_console.sim.dissection import SimulatedDissection
from bro_console.sim.mechanics import RetractionResult, inverted_elements
from bro_console.sim.mesh import TetMesh

PLANE = RetractionPlane((0.0, 1.0), 0.0)
PYBULLET_DT = 1.0 / 240.0
PYBULLET_DAMPING = 0.05
PYBULLET_MOVE_S = 1.5


def write_vtk(mesh: TetMesh, path: Path) -> None:
    """Legacy ASCII VTK unstructured grid of the tets (cell type 10), as pybullet's loader reads it."""
    lines = ["# vtk DataFile Version 2.0", "tissue", "ASCII", "DATASET UNSTRUCTURED_GRID", f"POINTS {mesh.n_nodes} double"]
    lines += [f"{x:.9f} {y:.9f} {z:.9f}" for x, y, z in mesh.nodes]
    lines.append(f"CELLS {mesh.n_tets} {5 * mesh.n_tets}")
    lines += [f"4 {a} {b} {c} {d}" for a, b, c, d in mesh.tets]
    lines.append(f"CELL_TYPES {mesh.n_tets}")
    lines += ["10"] * mesh.n_tets
    path.write_text("\n".join(lines) + "\n")


def ours(name: str, target_tets: int, seed: int, repeats: int) -> tuple[SimulatedDissection, RetractionResult, float]:
    config = load_scene_config(name)
    config = replace(config, mesh=replace(config.mesh, target_tets=target_tets))
    sim = SimulatedDissection.sample(config, seed)
    sim.retract(PLANE)  # warm-up: numba compilation, solver caches
    seconds = []
    for _ in range(repeats):
        sim.release()
        result = sim.retract(PLANE)
        seconds.append(result.seconds)
    return sim, result, float(np.median(seconds))


def pybullet_retraction(sim: SimulatedDissection, result: RetractionResult, settle_s: float) -> tuple[np.ndarray, float]:
    """Run the same retraction in pybullet; returns its end node positions (V, 3) and wall seconds."""
    import pybullet as p
    import pybullet_data

    mesh, scene = sim.scene.mesh, sim.scene
    with tempfile.TemporaryDirectory() as folder:
        vtk = Path(folder) / "tissue.vtk"
        write_vtk(mesh, vtk)
        client = p.connect(p.DIRECT)
        try:
            p.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD, physicsClientId=client)
            p.setGravity(0, 0, -scene.config.mechanics.gravity_m_s2, physicsClientId=client)
            p.setTimeStep(PYBULLET_DT, physicsClientId=client)
            p.setAdditionalSearchPath(pybullet_data.getDataPath())
            p.loadURDF("plane.urdf", physicsClientId=client)
            e, nu = scene.youngs_modulus_pa, scene.poisson_ratio
            soft = p.loadSoftBody(
                str(vtk), basePosition=[0, 0, 0], scale=1, mass=scene.density_kg_m3 * float(mesh.volumes().sum()),
                useNeoHookean=1, NeoHookeanMu=e / (2 * (1 + nu)), NeoHookeanLambda=e * nu / ((1 + nu) * (1 - 2 * nu)),
                NeoHookeanDamping=PYBULLET_DAMPING, useSelfCollision=0, frictionCoeff=0.5, collisionMargin=0.001,
                physicsClientId=client,
            )
            hinge = result.fold.hinge_point().tolist()
            axis = (-result.fold.hinge_direction()).tolist()  # goal_shape rotates n towards +z
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.002] * 3, physicsClientId=client)
            grip = p.createMultiBody(baseMass=10.0, baseCollisionShapeIndex=shape, basePosition=hinge, physicsClientId=client)
            p.setCollisionFilterGroupMask(grip, -1, 0, 0, physicsClientId=client)
            constraint = p.createConstraint(grip, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], hinge, physicsClientId=client)
            for node in sim.mechanics.pinned_disc_nodes():
                p.createSoftBodyAnchor(soft, int(node), -1, -1, physicsClientId=client)
            for node in result.grasp_nodes:
                p.createSoftBodyAnchor(soft, int(node), grip, -1, physicsClientId=client)
            steps = int(round((PYBULLET_MOVE_S + settle_s) / PYBULLET_DT))
            start = time.perf_counter()
            for k in range(steps):
                s = min(1.0, (k + 1) * PYBULLET_DT / PYBULLET_MOVE_S)
                orientation = p.getQuaternionFromAxisAngle(axis, s * result.angle)
                p.changeConstraint(constraint, jointChildPivot=hinge, jointChildFrameOrientation=orientation, maxForce=1e5, physicsClientId=client)
                p.stepSimulation(physicsClientId=client)
            seconds = time.perf_counter() - start
            _, positions = p.getMeshData(soft, -1, flags=p.MESH_DATA_SIMULATION_MESH, physicsClientId=client)
        finally:
            p.disconnect(client)
    return np.asarray(positions, dtype=np.float64), seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pybullet-seconds", type=float, default=1.0, help="settling time after the arc")
    args = parser.parse_args()

    print(f"{'primitive':10s} {'tets':>5s} {'discs':>5s} {'s/retraction':>12s} {'inverted':>8s} {'residual N':>10s}")
    at_500: dict[str, tuple[SimulatedDissection, RetractionResult, float]] = {}
    for name in PRIMITIVES:
        for target in (500, 2000):
            sim, result, seconds = ours(name, target, args.seed, args.repeats)
            if target == 500:
                at_500[name] = (sim, result, seconds)
            print(f"{name:10s} {sim.scene.mesh.n_tets:5d} {len(sim.scene.discs):5d} {seconds:12.3f} "
                  f"{result.inverted_elements:8d} {result.residual_n:10.1e}")

    print(f"\npybullet FEM soft body, same retraction, dt 1/240, damping {PYBULLET_DAMPING}, "
          f"{PYBULLET_MOVE_S} s arc + {args.pybullet_seconds} s settle")
    print(f"{'primitive':10s} {'tets':>5s} {'pybullet s':>10s} {'ours s':>7s} {'ratio':>6s} {'inverted':>8s} "
          f"{'mean diff mm':>12s} {'max diff mm':>11s} {'grasp err mm':>12s}")
    for name, (sim, result, seconds) in at_500.items():
        positions, pb_seconds = pybullet_retraction(sim, result, args.pybullet_seconds)
        distance = np.linalg.norm(positions - result.positions, axis=1) * 1e3
        grasp = np.linalg.norm(positions[result.grasp_nodes] - result.grasp_targets, axis=1).max() * 1e3
        print(f"{name:10s} {sim.scene.mesh.n_tets:5d} {pb_seconds:10.2f} {seconds:7.3f} {pb_seconds / seconds:6.1f} "
              f"{inverted_elements(sim.scene.mesh, positions):8d} {distance.mean():12.2f} {distance.max():11.2f} {grasp:12.2f}")


if __name__ == "__main__":
    main()
