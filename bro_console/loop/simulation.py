"""Build (or resume) a dissection loop on the built-in simulator: scene + SimDriver, composed by
:func:`~bro_console.loop.composition.build_loop` with the classifier and the store."""

from __future__ import annotations

from pathlib import Path

from bro_console.loop.composition import LoopParts, build_loop, recorded_classifier
from bro_console.loop.engine import DissectionLoop
from bro_console.loop.settings import LoopSettings
from bro_console.loop.stages import Classifier
from bro_console.records import SessionInfo, StepStore


def simulated_loop(
    scene: str,
    seed: int,
    settings: LoopSettings,
    store: StepStore | None = None,
    classifier: Classifier | None = None,
    psm_urdf: str | Path | None = None,
    weights: str | Path | None = None,
) -> DissectionLoop:
    """A new loop on ``Scene.sample(load_scene_config(scene), seed)`` driven through a :class:`SimDriver`.

    Args:
        scene: "box", "cylinder", "ellipsoid" or a path to a scene TOML file.
        seed: scene seed (the settings' seed drives the loop's own random choices).
        settings: loop settings.
        store: optional :class:`~bro_console.store.SessionStore` to record into (a new session).
        classifier: optional classifier (default: :func:`load_classifier` of ``weights``).
        psm_urdf: the arm's URDF for rendering and occlusion (default: the generated PSM model); its
            six DH joints must carry the generated model's joint names.
        weights: the ensemble file the classifier comes from (None: the shipped one); loaded when no
            ``classifier`` is given. The session row records it (``settings["weights"]``, path and
            sha256) unless a classifier is given without it.

    Raises:
        WeightsError: the weights cannot be loaded.
    """
    from bro_console.robot.arm_mesh import ArmMesh
    from bro_console.robot.sim_driver import SimDriver
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection

    sim = SimulatedDissection.sample(load_scene_config(scene), seed)
    info = SessionInfo(scene=str(scene), settings={"scene_seed": seed}, seed=settings.seed, robot_backend="sim")
    parts = LoopParts(SimDriver(sim, arm=ArmMesh(psm_urdf)), sim.query_points, info)
    return build_loop(parts, settings, store=store, classifier=classifier, weights=weights)


def resume_simulated_loop(store: StepStore, session_id: int, classifier: Classifier | None = None) -> DissectionLoop:
    """Continue a stored simulated session: the same scene and seed, the last committed step's state.

    Without ``classifier``, the ensemble file the session row names is loaded (the shipped one for older
    sessions); WeightsError if that file is missing or no longer the one recorded.
    """
    from bro_console.robot.sim_driver import SimDriver
    from bro_console.sim.config import load_scene_config
    from bro_console.sim.dissection import SimulatedDissection

    stored = store.session(session_id)
    if stored.info.robot_backend != "sim" or "scene_seed" not in stored.info.settings:
        raise ValueError(f"session {session_id} is not a simulated session (backend {stored.info.robot_backend!r})")
    settings = LoopSettings.from_json(stored.info.settings["loop"])
    sim = SimulatedDissection.sample(load_scene_config(stored.info.scene), int(stored.info.settings["scene_seed"]))
    classifier = recorded_classifier(settings, stored.info.settings.get("weights")) if classifier is None else classifier
    return DissectionLoop.from_store(store, session_id, SimDriver(sim), classifier)
