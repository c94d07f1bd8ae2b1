"""Settings of one dissection run (issue 5: everything a run may vary, stored with the session)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import TypedDict, cast

from bro_console.core.acquisition import ACQUISITION_FUNCTIONS
from bro_console.core.exposure import ExposurePolicy
from bro_console.core.incision import PRESETS, IncisionRule
from bro_console.core.retraction import PLANE_FAMILIES
from bro_console.core.sbhm import SOLVERS, EMSettings

GATE_MODES = ("autonomous", "supervised")
CLASSIFIERS = ("ensemble", "single-noisy")


class LoopSettingsJson(TypedDict, total=False):
    """:meth:`LoopSettings.to_json`: one key per field of :class:`LoopSettings` (a stored one may lack the
    fields added since it was written)."""

    acquisition: str
    eps: float | None
    gamma: float
    prior_variance: float
    em_iterations: int
    em_tol: float | None
    em_warm_start: bool
    em_accelerate: bool
    sbhm_solver: str
    incision_preset: str
    classifier: str
    logit_noise_std: float
    mc_samples: int
    plane_samples: int
    plane_family: str
    exposure_policy: str
    exposure_margin_m: float
    exposure_radius_m: float
    exposure_memory_steps: int
    max_steps: int
    confirm_empty_incisions: bool
    blas_threads: int | None
    segment_tissue: bool
    mode: str
    seed: int


@dataclass(frozen=True)
class LoopSettings:
    """Per-run settings of the loop (Algorithm 1).

    Attributes:
        acquisition: "ei", "nei", "ucb" or "random" (paper's baseline).
        eps: acquisition parameter; None = the paper's (EI 1.0, nEI 1.0, UCB 2.0).
        gamma: SBHM RBF width, m^-2 (1e4).
        prior_variance: SBHM prior variance sigma (1e4).
        em_iterations: EM iterations per update (the paper's method: 20).
        em_tol: optional EM stopping tolerance on xi (a different posterior; see SPEC section 2).
        em_warm_start: start each update's xi from the previous update's values (see ``SBHM.update``).
        em_accelerate: SQUAREM-accelerated EM (see ``SBHM.update``; meant with ``em_tol``).
            ``core.sbhm.EM_PRESETS`` names the paper's and our settings of these five fields
            (:meth:`with_em`).
        sbhm_solver: the SBHM update's solver (``SBHM.update``): "auto" (by size: the spectral solver on
            a hinge lattice finer than its RBF such as 2.5 mm, else the exact data- or weight-space form, or
            from ``core.sbhm.LOCAL_MIN_DIM`` weights under a prior variance of at most
            ``LOCAL_MAX_PRIOR_VARIANCE`` the local solver, issue 25), "data", "weight", "local" or "spectral".
        incision_preset: "simulation" (0.9, 50 %) or "real-world" (0.83, 41 %).
        classifier: "ensemble" (all members) or "single-noisy" (member 0 with Gaussian logit noise).
        logit_noise_std: std of the logit noise for "single-noisy" (paper: 2).
        mc_samples: Monte-Carlo draws for Sigma_f.
        plane_samples: candidate planes for the retraction planner.
        plane_family: "centre" (the paper's planes through the tissue centre, optimising the direction
            only) or "free" (the offset is optimised too; an extension); see
            :mod:`bro_console.core.retraction`.
        exposure_policy: what the loop does when a retraction did not expose its q* (issue 21;
            :mod:`bro_console.core.exposure`): "none" (the paper's loop), "tabu" or "margin".
        exposure_margin_m, exposure_radius_m, exposure_memory_steps: the policy's parameters
            (:class:`~bro_console.core.exposure.ExposurePolicy`).
        max_steps: step limit (paper: 20).
        confirm_empty_incisions: open the incision gate even when there is no candidate (so an operator
            can add cuts by hand); by default such a gate is skipped and recorded as skipped.
        segment_tissue: keep only the tissue of each observed cloud (remove the surface plane, keep the
            largest cluster; :func:`bro_console.camera.segmentation.segment_tissue`): for real cameras,
            whose clouds include the table. The simulator renders the tissue alone.
        blas_threads: BLAS threads for the SBHM update and prediction (None: the library's default).
            One is the default: on a shared 2-core machine a 2-thread OpenBLAS Cholesky of the EM's
            u x u systems ran 10-40x slower than one thread (benchmarks/bench_sbhm.py --threads).
        mode: "autonomous" (gates approve at once) or "supervised" (gates wait for the operator).
        seed: seed of every random choice of the run.
    """

    acquisition: str = "ei"
    eps: float | None = None
    gamma: float = 1e4
    prior_variance: float = 1e4
    em_iterations: int = 20
    em_tol: float | None = None
    em_warm_start: bool = False
    em_accelerate: bool = False
    sbhm_solver: str = "auto"
    incision_preset: str = "simulation"
    classifier: str = "ensemble"
    logit_noise_std: float = 2.0
    mc_samples: int = 500
    plane_samples: int = 2000
    plane_family: str = "centre"
    exposure_policy: str = "margin"
    exposure_margin_m: float = 0.02
    exposure_radius_m: float = 0.01
    exposure_memory_steps: int = 5
    max_steps: int = 20
    confirm_empty_incisions: bool = False
    blas_threads: int | None = 1
    segment_tissue: bool = False
    mode: str = "autonomous"
    seed: int = 0

    def __post_init__(self) -> None:
        checks = [
            (self.acquisition in ACQUISITION_FUNCTIONS, f"acquisition must be one of {ACQUISITION_FUNCTIONS}"),
            (self.incision_preset in PRESETS, f"incision_preset must be one of {tuple(PRESETS)}"),
            (self.plane_family in PLANE_FAMILIES, f"plane_family must be one of {PLANE_FAMILIES}"),
            (self.classifier in CLASSIFIERS, f"classifier must be one of {CLASSIFIERS}"),
            (self.mode in GATE_MODES, f"mode must be one of {GATE_MODES}"),
            (self.gamma > 0 and self.prior_variance > 0, "gamma and prior_variance must be positive"),
            (self.em_iterations >= 1 and self.max_steps >= 1, "em_iterations and max_steps must be >= 1"),
            (self.mc_samples >= 2 and self.plane_samples >= 1, "mc_samples >= 2 and plane_samples >= 1"),
            (self.em_tol is None or self.em_tol > 0, "em_tol must be None or positive"),
            (self.sbhm_solver in SOLVERS, f"sbhm_solver must be one of {SOLVERS}"),
            (self.logit_noise_std >= 0, "logit_noise_std must be >= 0"),
            (self.blas_threads is None or self.blas_threads >= 1, "blas_threads must be None or >= 1"),
            (0 <= self.seed < 2**63, "seed must be in [0, 2**63)"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"LoopSettings: {message}")
        try:
            self.exposure
        except ValueError as error:
            raise ValueError(f"LoopSettings: {error}") from None

    @property
    def exposure(self) -> ExposurePolicy:
        """The exposure policy of these settings."""
        return ExposurePolicy(self.exposure_policy, self.plane_family, self.exposure_margin_m,
                              self.exposure_radius_m, self.exposure_memory_steps)

    @property
    def em_settings(self) -> EMSettings:
        """The map's prior and EM settings as one value."""
        return EMSettings(self.prior_variance, self.em_iterations, self.em_tol, self.em_accelerate, self.em_warm_start)

    def with_em(self, em: EMSettings) -> "LoopSettings":
        """These settings with the map's prior and EM replaced by ``em`` (e.g. ``EM_PRESETS["converged"]``)."""
        return replace(self, prior_variance=em.prior_variance, em_iterations=em.max_iterations, em_tol=em.tol,
                       em_accelerate=em.accelerate, em_warm_start=em.warm_start)

    @property
    def incision_rule(self) -> IncisionRule:
        """The incision rule of the preset."""
        return PRESETS[self.incision_preset]

    def to_json(self) -> LoopSettingsJson:
        """Plain-JSON form (stored in the session row)."""
        return cast(LoopSettingsJson, asdict(self))  # the fields are str, float, int, bool or None

    @classmethod
    def from_json(cls, data: LoopSettingsJson) -> "LoopSettings":
        """Inverse of :meth:`to_json`; unknown keys are refused with their names.

        Settings stored before ``plane_family`` existed were run with free-offset planes, so a missing
        ``plane_family`` reads as "free" (a resumed old session plans as it did); those stored before
        ``exposure_policy`` ran without exposure feedback ("none").
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"LoopSettings: unknown settings {unknown}")
        stored: LoopSettingsJson = {"plane_family": "free", "exposure_policy": "none", **data}
        return cls(**stored)
