"""Build (or resume) a dissection loop on the built-in simulator: scene + SimDriver + classifier + store."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bro_console.loop.engine import DissectionLoop
from bro_console.records import SessionInfo
from bro_console.loop.settings import LoopSettings


def load_classifier(settings: LoopSettings, weights: str | Path | None = None) -> Any:
    """The shipped (or given) ensemble; for ``classifier="single-noisy"`` member 0 with logit noise."""
    from bro_console.perception.ensemble import AttachmentEnsemble

    if settings.classifier == "single-noisy":
        ensemble = AttachmentEnsemble.load(weights, logit_noise_std=settings.logit_noise_std, noise_seed=settings.seed)
        return ensemble.member(0)
    return AttachmentEnsemble.load(weights)


def simulated_loop(
    scene: str,
    seed: int,
    settings: LoopSettings,
    store: Any | None = None,
    classifier: Any | None = None,
    psm_urdf: str | Path | None = None,
) -> DissectionLoop:
    """A new loop on ``Scene.sample(load_scene_config(scene), seed)`` driven through a :class:`SimDriver`.

    Args:
        scene: "box", "cylinder", "ellipsoid" or a path to a scene TOML file.
        seed: scene seed (the settings' seed drives the loop's own random choices).
        settings: loop settings.
        store: optional :class:`~bro_console.store.SessionStore` to record into (a new session).
        classifier: optional classifier (default :func:`load_classifier`).
        psm_urdf: the arm's URDF for rendering and occlusion (default: the generated PSM model); its
            six DH joints must carry the generated model's joint names.
    """
    from bro_console.robot.arm_mesh import ArmMesh
    from bro_console.robot.sim_driver import SimDriver
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection

    arm = ArmMesh(psm_urdf)
    config = load_scene_config(scene)
    sim = SimulatedDissection.sample(config, seed)
    classifier = load_classifier(settings) if classifier is None else classifier
    info = SessionInfo(scene=str(scene), settings={"scene_seed": seed}, seed=settings.seed, robot_backend="sim")
    return DissectionLoop(SimDriver(sim, arm=arm), classifier, sim.query_points, settings, store=store,
                          session_info=info)


def resume_simulated_loop(store: Any, session_id: int, classifier: Any | None = None) -> DissectionLoop:
    """Continue a stored simulated session: the same scene and seed, the last committed step's state."""
    from bro_console.robot.sim_driver import SimDriver
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection

    stored = store.session(session_id)
    if stored.info.robot_backend != "sim" or "scene_seed" not in stored.info.settings:
        raise ValueError(f"session {session_id} is not a simulated session (backend {stored.info.robot_backend!r})")
    settings = LoopSettings.from_json(stored.info.settings["loop"])
    sim = SimulatedDissection.sample(load_scene_config(stored.info.scene), int(stored.info.settings["scene_seed"]))
    classifier = load_classifier(settings) if classifier is None else classifier
    return DissectionLoop.from_store(store, session_id, SimDriver(sim), classifier)
