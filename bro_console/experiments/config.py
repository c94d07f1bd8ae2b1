"""What an experiment runs: the study's settings, its presets, the classifier it uses, its units of work.

One *unit* is one headless dissection: (scene, trial, method). Every method of a (scene, trial) pair gets
the same trial seed, used both as the scene seed (same tissue, discs, stiffness) and as the loop's seed
(same first, random q*), so methods are compared paired, trial by trial. The noise study (paper Sec.
"Simulated Tissue Dissections", Fig. on classifier noise) is the extra method :data:`NOISE_METHOD`: a
single ensemble member with Gaussian logit noise, run with EI ("incisions and retractions according to
the SBHM predictive distribution as normal").
"""

from __future__ import annotations

import hashlib
import zlib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from bro_console.core.acquisition import ACQUISITION_FUNCTIONS, PAPER_ACQUISITIONS
from bro_console.core.retraction import PLANE_FAMILIES

NOISE_METHOD = "noise"
"""Method name of the noise-study dissections (single member, logit noise, EI)."""

NOISE_ACQUISITION = "ei"
PAPER_METHODS = PAPER_ACQUISITIONS  # ("ei", "nei", "ucb", "random"): the registry's in-paper functions
PAPER_SCENES = ("box", "cylinder", "ellipsoid")


@dataclass(frozen=True)
class ClassifierSource:
    """Where a worker gets its classifier (picklable, so it travels to process-pool and Ray workers).

    Attributes:
        weights: path of an ensemble file; None = the shipped ``scenes/models/attachment_ensemble.pt``.
        untrained_members: if set, ignore ``weights`` and use an untrained ensemble with seeded random
            weights and this many members (tests and development only: its numbers mean nothing).
    """

    weights: str | None = None
    untrained_members: int | None = None

    def __post_init__(self) -> None:
        if self.untrained_members is not None and self.untrained_members < 1:
            raise ValueError(f"untrained_members must be None or >= 1, got {self.untrained_members}")

    def describe(self) -> str:
        """One line for the report."""
        if self.untrained_members is not None:
            return f"UNTRAINED ensemble of {self.untrained_members} seeded random members (not a real result)"
        return f"ensemble weights {self.weights or 'scenes/models/attachment_ensemble.pt (shipped)'}"

    def check(self) -> None:
        """FileNotFoundError now, in the caller, rather than in every worker, if the weights are missing."""
        if self.untrained_members is None:
            from bro_console.perception.ensemble import SHIPPED_PATH

            path = Path(self.weights) if self.weights else SHIPPED_PATH
            if not path.is_file():
                raise FileNotFoundError(f"no ensemble weights at {path} (train them, or pass --weights)")

    def record(self) -> dict[str, Any]:
        """What ``experiment.json`` pins of the classifier: ``weights`` and ``untrained_members`` as given,
        and ``sha256``, the hex digest of the weights file used (the shipped one for None; None untrained)."""
        digest = None
        if self.untrained_members is None:
            from bro_console.perception.ensemble import SHIPPED_PATH

            digest = hashlib.sha256(Path(self.weights or SHIPPED_PATH).read_bytes()).hexdigest()
        return {"weights": self.weights, "untrained_members": self.untrained_members, "sha256": digest}

    def load(self, logit_noise_std: float = 0.0, noise_seed: int = 0, single_member: bool = False) -> Any:
        """The ensemble (or its member 0 with logit noise, for the noise study)."""
        from bro_console.perception.ensemble import AttachmentEnsemble
        from bro_console.perception.model import AttachmentNet, ModelConfig

        if self.untrained_members is not None:
            net = AttachmentNet(ModelConfig(), list(range(self.untrained_members)))
            ensemble = AttachmentEnsemble(net, logit_noise_std=logit_noise_std, noise_seed=noise_seed)
        else:
            ensemble = AttachmentEnsemble.load(self.weights, logit_noise_std=logit_noise_std, noise_seed=noise_seed)
        return ensemble.member(0) if single_member else ensemble


@dataclass(frozen=True)
class ExperimentConfig:
    """The study.

    Attributes:
        scenes: scene names ("box", "cylinder", "ellipsoid") or scene TOML paths.
        trials: trials per scene (paper: 30).
        steps: step limit per dissection (paper: 20).
        methods: acquisition functions compared (paper: ei, nei, ucb, random; ours adds bald).
        seed: master seed; trial seeds derive from (seed, scene, trial).
        noise_study: also run the single-noisy-classifier dissections.
        logit_noise_std: the noise study's logit noise (paper: 2).
        mc_samples: Monte-Carlo draws for Sigma_f (loop default 500).
        em_iterations: SBHM EM iterations per update (paper: 20); the budget when ``em_tol`` is set.
        prior_variance: SBHM initial prior variance (paper: 1e4).
        em_tol: EM stopping tolerance on xi (paper: None, run all iterations).
        em_accelerate: SQUAREM-accelerated EM (paper: False). ``core.sbhm.EM_PRESETS["converged"]`` holds
            our choice of these four (docs/results/em_settings.md).
        plane_samples: candidate retraction planes per step (loop default 2000).
        plane_family: retraction planes, "centre" (the paper's half-planes through the tissue centre) or
            "free" (the offset optimised too); see :mod:`bro_console.core.retraction`.
    """

    scenes: tuple[str, ...] = PAPER_SCENES
    trials: int = 30
    steps: int = 20
    methods: tuple[str, ...] = (*PAPER_METHODS, "bald")
    seed: int = 0
    noise_study: bool = True
    logit_noise_std: float = 2.0
    mc_samples: int = 500
    em_iterations: int = 20
    prior_variance: float = 1e4
    em_tol: float | None = None
    em_accelerate: bool = False
    plane_samples: int = 2000
    plane_family: str = "centre"

    def __post_init__(self) -> None:
        object.__setattr__(self, "scenes", tuple(self.scenes))
        object.__setattr__(self, "methods", tuple(self.methods))
        unknown = [m for m in self.methods if m not in ACQUISITION_FUNCTIONS]
        if unknown:
            raise ValueError(f"methods: unknown acquisition {unknown}; choose from {ACQUISITION_FUNCTIONS}")
        if not self.methods or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods must be non-empty and distinct, got {self.methods}")
        if not self.scenes or len(set(self.scenes)) != len(self.scenes):
            raise ValueError(f"scenes must be non-empty and distinct, got {self.scenes}")
        if self.trials < 1 or self.steps < 1:
            raise ValueError(f"trials and steps must be >= 1, got {self.trials} and {self.steps}")
        if not 0 <= self.seed < 2**32:
            raise ValueError(f"seed must be in [0, 2**32), got {self.seed}")
        if self.mc_samples < 2 or self.em_iterations < 1 or self.plane_samples < 1:
            raise ValueError("mc_samples must be >= 2, em_iterations and plane_samples >= 1")
        if self.plane_family not in PLANE_FAMILIES:
            raise ValueError(f"plane_family must be one of {PLANE_FAMILIES}, got {self.plane_family!r}")

    @property
    def all_methods(self) -> tuple[str, ...]:
        """The compared methods, plus :data:`NOISE_METHOD` with the noise study."""
        return (*self.methods, NOISE_METHOD) if self.noise_study else self.methods

    def trial_seed(self, scene: str, trial: int) -> int:
        """Seed of (scene, trial), shared by every method: scene seed and loop seed alike."""
        key = zlib.crc32(Path(scene).stem.encode())
        return int(np.random.SeedSequence([self.seed, key, trial]).generate_state(1, np.uint32)[0])

    def units(self) -> list["TrialUnit"]:
        """Every (scene, trial, method) dissection, trial-major (a study cut short by a time budget
        still covers every scene and method with its first trials)."""
        return [
            TrialUnit(scene, trial, method, self.trial_seed(scene, trial), self)
            for trial in range(self.trials)
            for scene in self.scenes
            for method in self.all_methods
        ]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> "ExperimentConfig":
        """Inverse of :meth:`to_json`. Studies stored before ``plane_family`` existed were run with
        free-offset planes, so a missing ``plane_family`` reads as "free"."""
        return cls(**{"plane_family": "free", **data})


@dataclass(frozen=True)
class TrialUnit:
    """One dissection: (scene, trial, method) with its trial seed and the study it belongs to."""

    scene: str
    trial: int
    method: str
    seed: int
    config: ExperimentConfig = field(repr=False)

    @property
    def key(self) -> str:
        """File-name-safe identity, e.g. ``box-007-ei``."""
        return f"{Path(self.scene).stem}-{self.trial:03d}-{self.method}"

    def loop_settings(self) -> Any:
        from bro_console.loop.settings import LoopSettings

        noisy = self.method == NOISE_METHOD
        return LoopSettings(
            acquisition=NOISE_ACQUISITION if noisy else self.method,
            classifier="single-noisy" if noisy else "ensemble",
            logit_noise_std=self.config.logit_noise_std,
            mc_samples=self.config.mc_samples,
            em_iterations=self.config.em_iterations,
            prior_variance=self.config.prior_variance,
            em_tol=self.config.em_tol,
            em_accelerate=self.config.em_accelerate,
            plane_samples=self.config.plane_samples,
            plane_family=self.config.plane_family,
            max_steps=self.config.steps,
            seed=self.seed,
        )


PRESETS: dict[str, ExperimentConfig] = {
    # Sized for the 2-core development machine (< 15 minutes); enough trials to see the ordering,
    # not to resolve small differences.
    "quick": ExperimentConfig(trials=6, steps=12, mc_samples=200, plane_samples=1000),
    "paper": ExperimentConfig(),
}


def preset(name: str, **overrides: Any) -> ExperimentConfig:
    """A preset with some fields replaced (None values are ignored)."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {tuple(PRESETS)}, got {name!r}")
    return replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})
