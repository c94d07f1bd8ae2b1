"""Build (or resume) a dissection loop on the built-in simulator: scene + SimDriver + classifier + store."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from bro_console.loop.engine import DissectionLoop
from bro_console.records import SessionInfo
from bro_console.loop.settings import LoopSettings


class WeightsError(ValueError):
    """Ensemble weights that cannot be used: no such file, not a compatible ensemble, or not the file a
    session was recorded with."""


def weights_record(weights: str | Path) -> dict[str, str]:
    """What a session row records of its ensemble file: ``{"path": absolute path, "sha256": hex digest}``."""
    path = Path(weights).resolve()
    return {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def load_classifier(settings: LoopSettings, weights: str | Path | None = None) -> Any:
    """The shipped (or given) ensemble; for ``classifier="single-noisy"`` member 0 with logit noise.

    Raises:
        WeightsError: ``weights`` (or the shipped file) is missing or is not a compatible ensemble file.
    """
    from bro_console.perception.ensemble import SHIPPED_PATH, AttachmentEnsemble

    noise = {"logit_noise_std": settings.logit_noise_std, "noise_seed": settings.seed}
    try:
        ensemble = AttachmentEnsemble.load(weights, **(noise if settings.classifier == "single-noisy" else {}))
    except FileNotFoundError as error:
        raise WeightsError(str(error)) from error
    except Exception as error:  # whatever torch or the format check raise: the file is not an ensemble we can use
        detail = f"{type(error).__name__}: {' '.join(str(error).split())[:200]}"
        raise WeightsError(f"{weights or SHIPPED_PATH} is not a compatible attachment-ensemble file ({detail})") from error
    return ensemble.member(0) if settings.classifier == "single-noisy" else ensemble


def _recorded_classifier(settings: LoopSettings, record: dict[str, str] | None) -> Any:
    """The classifier of a stored session: the ensemble file its row names, if unchanged (the shipped one
    for sessions recorded before rows named it)."""
    if record is None:
        return load_classifier(settings)
    path = Path(record["path"])
    if not path.is_file() or weights_record(path)["sha256"] != record["sha256"]:
        state = "is missing" if not path.is_file() else "has changed since"
        raise WeightsError(f"the session was recorded with ensemble weights {path} (sha256 "
                           f"{record['sha256'][:12]}...), which {state}; it cannot be resumed with other weights")
    return load_classifier(settings, path)


def simulated_loop(
    scene: str,
    seed: int,
    settings: LoopSettings,
    store: Any | None = None,
    classifier: Any | None = None,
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

    arm = ArmMesh(psm_urdf)
    config = load_scene_config(scene)
    sim = SimulatedDissection.sample(config, seed)
    if classifier is None:
        from bro_console.perception.ensemble import SHIPPED_PATH

        classifier = load_classifier(settings, weights)
        weights = SHIPPED_PATH if weights is None else weights
    row: dict[str, Any] = {"scene_seed": seed}
    if weights is not None:
        row["weights"] = weights_record(weights)
    info = SessionInfo(scene=str(scene), settings=row, seed=settings.seed, robot_backend="sim")
    return DissectionLoop(SimDriver(sim, arm=arm), classifier, sim.query_points, settings, store=store,
                          session_info=info)


def resume_simulated_loop(store: Any, session_id: int, classifier: Any | None = None) -> DissectionLoop:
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
    classifier = _recorded_classifier(settings, stored.info.settings.get("weights")) if classifier is None else classifier
    return DissectionLoop.from_store(store, session_id, SimDriver(sim), classifier)
