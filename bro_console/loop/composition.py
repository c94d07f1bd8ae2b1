"""The one place a dissection loop is assembled from typed parts, for every backend.

:func:`build_loop` takes the driver (simulator, emulated or real dVRK, recording), the query grid and what
the session row records (:class:`LoopParts`), the settings, the store and the classifier (the shipped or
given ensemble file is loaded when none is given, and its path and sha256 go into the session row). The
backend modules (:mod:`~bro_console.loop.simulation`, :mod:`~bro_console.loop.emulated_dvrk`,
:mod:`~bro_console.loop.real_dvrk`, :mod:`~bro_console.loop.recorded`) only build their parts; the dVRK
ones take the CRTK transport as a parameter (:data:`~bro_console.robot.transport.TransportFactory`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, replace
from pathlib import Path

from bro_console.loop.array_types import Floats
from bro_console.loop.engine import DissectionLoop
from bro_console.loop.settings import LoopSettings
from bro_console.loop.stages import Classifier
from bro_console.records import SessionInfo, StepStore
from bro_console.robot.driver import RobotDriver
from bro_console.robot.ik import SerialKinematics


class WeightsError(ValueError):
    """Ensemble weights that cannot be used: no such file, not a compatible ensemble, or not the file a
    session was recorded with."""


def weights_record(weights: str | Path) -> dict[str, str]:
    """What a session row records of its ensemble file: ``{"path": absolute path, "sha256": hex digest}``."""
    path = Path(weights).resolve()
    return {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def load_classifier(settings: LoopSettings, weights: str | Path | None = None) -> Classifier:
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


def recorded_classifier(settings: LoopSettings, record: dict[str, str] | None) -> Classifier:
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


@dataclass(frozen=True, eq=False)
class LoopParts:
    """What one backend contributes to a loop.

    Attributes:
        driver: the arm (and camera) the loop commands.
        query_points: (N, 3) float64 query grid, metres, scene frame, z = 0.
        session: the session row's scene, backend and settings (the loop adds its own settings and seed).
        tissue_centre: (2,) the point the "centre" planes pass through (None: the driver's when simulated,
            else the grid's centroid).
        kinematics: the arm's kinematics for trajectory planning (None: the generated PSM model).
    """

    driver: RobotDriver
    query_points: Floats
    session: SessionInfo
    tissue_centre: Floats | None = None
    kinematics: SerialKinematics | None = None


def build_loop(parts: LoopParts, settings: LoopSettings, *, store: StepStore | None = None,
               classifier: Classifier | None = None, weights: str | Path | None = None) -> DissectionLoop:
    """A new loop on ``parts`` (a new session in ``store``, if given).

    Args:
        parts: the backend's parts.  settings: the loop's settings.  store: the session store, or None.
        classifier: the attachment classifier; None: loaded from ``weights`` (None: the shipped file).
        weights: the ensemble file; recorded in the session row (path and sha256) when it is loaded here or
            named with a given classifier.

    Raises:
        WeightsError: the weights cannot be loaded.
    """
    from bro_console.perception.ensemble import SHIPPED_PATH

    if classifier is None:
        classifier = load_classifier(settings, weights)
        weights = SHIPPED_PATH if weights is None else weights
    session = parts.session
    if weights is not None:
        session = replace(session, settings={**session.settings, "weights": weights_record(weights)})
    return DissectionLoop(parts.driver, classifier, parts.query_points, settings, store=store, session_info=session,
                          kinematics=parts.kinematics, tissue_centre=parts.tissue_centre)
