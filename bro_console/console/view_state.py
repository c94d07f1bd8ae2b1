"""Everything the console draws for one step of the dissection loop, as one validated dataclass.

The loop (or a replay of the session store) builds a :class:`ConsoleView` per step and hands it to
``Console.show``; nothing in the console reads the loop's state any other way. All positions are in the
scene frame (metres), whose z = 0 plane is the resection surface S (SPEC section 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bro_console.camera.frames import CameraPose
from bro_console.loop.arm_drawing import ArmLinkMesh
from bro_console.loop.array_types import Colors, Floats, Indices, Mask
from bro_console.records import GATES, Gate

# Layer names of the heat map, in the paper's vocabulary (SPEC sections 2-5).
POSTERIOR_MEAN = "posterior_mean"
POSTERIOR_STD = "posterior_std"
ACQUISITION = "acquisition"
CLASSIFIER_VOTES = "classifier_votes"
OCCLUSION = "occlusion"
GROUND_TRUTH = "ground_truth"


@dataclass(frozen=True)
class ConsoleView:
    """The state of one step, as the operator sees it.

    Attributes:
        step: index of the step shown (0-based).
        tissue_vertices: (V, 3) float, metres, scene frame: the current tissue surface.
        tissue_faces: (F, 3) int triangle indices into ``tissue_vertices``.
        query_points: (N, 3) float, metres, scene frame: the query grid Q on S.
        layers: heat-map layers, name -> (N,) float values on the query points (names such as
            ``POSTERIOR_MEAN``; probabilities in [0, 1], the acquisition value in its own units).
        cloud_points: (n, 3) float, metres, scene frame: the observed partial point cloud P_t.
        cloud_colors: (n, 3) uint8 RGB of ``cloud_points`` (None: drawn in one colour).
        acquisition_index: index into ``query_points`` of the acquisition point q* (None: no proposal).
        retraction_plane: (a, b, c) of the proposed plane a x + b y = c, (a, b) a unit vector; the lifted
            side is a x + b y >= c (None: no proposal).
        lifted_mask: (N,) bool, query points on the lifted side of ``retraction_plane``.
        incision_candidates: (k,) int indices into ``query_points``.
        cut_disc_centres: (D, 3) float, metres, scene frame: centres of the discs cut so far.
        cut_disc_radii: (D,) float, metres.
        arm_links: the arm's link meshes at this step (empty: no arm drawn).
        camera: the depth camera (None: no frustum drawn).
        latest_step: the newest step that exists (the step slider's range); defaults to ``step``.
        auprc: AUPRC of the posterior mean against the attachment truth at this step (simulation only).
        discs_left: attachment discs still attached (simulation only).
        mode: the loop's mode, "supervised" or "autonomous" (None: unknown; the panel keeps its choice).
        acquisition_function: the loop's acquisition function name, e.g. "ei" (None: unknown).
        pending_gate: the gate waiting for the operator ("retraction": q* and the plane; "incision": the
            candidates), or None (nothing to approve: running, autonomous, or a stored step).
        status: one line of status text for every viewer ("step 3: waiting for approval").
        missed_q_star: index of the q* the last retraction did not expose (issue 21), or None.
        exposure_note: what the loop does about it, in words ("" when the last retraction exposed q*).
        proposal_id: (gate id, revision) of the pending proposal: what an operator's decision names, so it
            can never apply to another proposal; None when nothing is pending.
        overridden: the pending proposal is an operator's override, not the planner's.
        executing: the q* and plane shown are the retraction being carried out now (approved, not yet
            released), not a proposal.
        paused, emergency_stopped, finished: the loop's run state (what the controls may do).
        grasp_point: (3,) metres, scene frame: where the arm will grasp for the retraction shown (the far
            edge of the lifted side, as the loop's trajectory stage picks it), or None.
        metrics_step: the step whose record the metrics (``auprc``, ``discs_left``) and the map come from,
            where the metrics plot and the inspector's history put them: ``step`` for a stored step, the
            last committed step while step t runs live (its map is step t - 1's); None when they are no
            record's (the prior, or this step's posterior at its incision gate, before it is recorded).
        prior: no observation has entered the map yet (the layers are the prior's).
        stored: a step from the session store shown for step-through (nothing here is live).
    """

    step: int
    tissue_vertices: Floats
    tissue_faces: Indices
    query_points: Floats
    layers: dict[str, Floats]
    cloud_points: Floats | None = None
    cloud_colors: Colors | None = None
    acquisition_index: int | None = None
    retraction_plane: tuple[float, float, float] | None = None
    lifted_mask: Mask | None = None
    incision_candidates: Indices = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    cut_disc_centres: Floats = field(default_factory=lambda: np.zeros((0, 3)))
    cut_disc_radii: Floats = field(default_factory=lambda: np.zeros(0))
    arm_links: tuple[ArmLinkMesh, ...] = ()
    camera: CameraPose | None = None
    latest_step: int | None = None
    auprc: float | None = None
    discs_left: int | None = None
    mode: str | None = None
    acquisition_function: str | None = None
    pending_gate: Gate | None = None
    status: str = ""
    missed_q_star: int | None = None
    exposure_note: str = ""
    proposal_id: tuple[int, int] | None = None
    overridden: bool = False
    executing: bool = False
    paused: bool = False
    emergency_stopped: bool = False
    finished: bool = False
    grasp_point: Floats | None = None
    metrics_step: int | None = None
    prior: bool = False
    stored: bool = False

    def __post_init__(self) -> None:
        if self.step < 0:
            raise ValueError(f"step must be >= 0, got {self.step}")
        if self.auprc is not None and not 0.0 <= self.auprc <= 1.0:
            raise ValueError(f"auprc must lie in [0, 1], got {self.auprc}")
        if self.discs_left is not None and self.discs_left < 0:
            raise ValueError(f"discs_left must be >= 0, got {self.discs_left}")
        if self.mode not in (None, "supervised", "autonomous"):
            raise ValueError(f"mode must be 'supervised', 'autonomous' or None, got {self.mode!r}")
        if self.pending_gate is not None and self.pending_gate not in GATES:
            raise ValueError(f"pending_gate must be one of {GATES} or None, got {self.pending_gate!r}")
        if self.metrics_step is not None and self.metrics_step < 0:
            raise ValueError(f"metrics_step must be None or >= 0, got {self.metrics_step}")
        if self.latest_step is not None and self.latest_step < self.step:
            raise ValueError(f"latest_step must be >= step ({self.step}), got {self.latest_step}")
        _check_mesh("tissue", self.tissue_vertices, self.tissue_faces)
        n = _check_points("query_points", self.query_points)
        if n == 0:
            raise ValueError("query_points must hold at least one point")
        if not self.layers:
            raise ValueError("layers must hold at least one layer")
        for name, values in self.layers.items():
            if np.shape(values) != (n,):
                raise ValueError(f"layers[{name!r}] must have shape ({n},), got {np.shape(values)}")
            if not np.all(np.isfinite(values)):
                raise ValueError(f"layers[{name!r}] must be finite")
        if self.cloud_points is not None:
            m = _check_points("cloud_points", self.cloud_points)
            if self.cloud_colors is not None and np.shape(self.cloud_colors) != (m, 3):
                raise ValueError(f"cloud_colors must have shape ({m}, 3), got {np.shape(self.cloud_colors)}")
        elif self.cloud_colors is not None:
            raise ValueError("cloud_colors given without cloud_points")
        if self.missed_q_star is not None and not 0 <= self.missed_q_star < n:
            raise ValueError(f"missed_q_star must be in [0, {n}), got {self.missed_q_star}")
        if self.acquisition_index is not None and not 0 <= self.acquisition_index < n:
            raise ValueError(f"acquisition_index must be in [0, {n}), got {self.acquisition_index}")
        if self.retraction_plane is not None:
            a, b, _ = self.retraction_plane
            if abs(np.hypot(a, b) - 1.0) > 1e-6:
                raise ValueError(f"retraction_plane (a, b) must be a unit vector, got ({a}, {b})")
        if self.grasp_point is not None and (np.shape(self.grasp_point) != (3,)
                                             or not np.all(np.isfinite(self.grasp_point))):
            raise ValueError(f"grasp_point must be a finite (3,) vector, got shape {np.shape(self.grasp_point)}")
        if self.lifted_mask is not None and np.shape(self.lifted_mask) != (n,):
            raise ValueError(f"lifted_mask must have shape ({n},), got {np.shape(self.lifted_mask)}")
        candidates = np.asarray(self.incision_candidates)
        if candidates.ndim != 1 or (candidates.size and (candidates.min() < 0 or candidates.max() >= n)):
            raise ValueError(f"incision_candidates must be a 1-D array of indices in [0, {n})")
        d = _check_points("cut_disc_centres", self.cut_disc_centres)
        if np.shape(self.cut_disc_radii) != (d,):
            raise ValueError(f"cut_disc_radii must have shape ({d},), got {np.shape(self.cut_disc_radii)}")

    @property
    def n_query_points(self) -> int:
        """N, the number of query points."""
        return int(self.query_points.shape[0])

    @property
    def map_entropy_bits(self) -> float | None:
        """Mean binary entropy of the posterior mean over the query points, bits (None without that layer).

        H = -(1/N) sum_j [p_j log2 p_j + (1 - p_j) log2 (1 - p_j)], p = the POSTERIOR_MEAN layer: 1 for a map
        that knows nothing (p = 1/2 everywhere), 0 for a certain one.
        """
        if POSTERIOR_MEAN not in self.layers:
            return None
        p = np.clip(np.asarray(self.layers[POSTERIOR_MEAN], dtype=np.float64), 1e-12, 1 - 1e-12)
        return float(np.mean(-(p * np.log2(p) + (1 - p) * np.log2(1 - p))))

    @property
    def newest_step(self) -> int:
        """The newest step that exists (``latest_step``, or ``step`` when that is unset)."""
        return self.step if self.latest_step is None else self.latest_step


def _check_points(name: str, points: Floats) -> int:
    shape = np.shape(points)
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError(f"{name} must be finite")
    return int(shape[0])


def _check_mesh(name: str, vertices: Floats, faces: Indices) -> None:
    v = _check_points(f"{name} vertices", vertices)
    shape = np.shape(faces)
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"{name} faces must have shape (F, 3), got {shape}")
    if shape[0] and (np.min(faces) < 0 or np.max(faces) >= v):
        raise ValueError(f"{name} faces must index vertices in [0, {v})")
