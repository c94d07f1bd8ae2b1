"""The attachment classifier ensemble {f_theta_j}, j = 1..N_e (SPEC section 3, paper Sec. Classifier).

:class:`AttachmentEnsemble` wraps the stacked :class:`~bro_console.perception.model.AttachmentNet`:
``predict_proba(cloud, query_points)`` evaluates all members in one batched pass and returns
(N_e, N, 3) class probabilities {0 not attached, 1 attached, 2 occluded}.

Input handling (validated here, at the public boundary):

* ``cloud`` must be (n, 3) with n >= 1 and ``query_points`` (N, 3) with N >= 1, all finite; otherwise
  ``ValueError`` naming the argument.
* Clouds with more than ``ModelConfig.n_points`` points are subsampled to that many, and the global
  feature sees ``ModelConfig.global_points`` of those: each time the points are sorted lexicographically
  and a fixed-seed random subset is taken, so the result depends on the set of points, not on their
  order.
* Cloud points outside the trained workspace (normalised |x| or |y| > ``workspace_limit``, or z outside
  [-workspace_limit, workspace_limit]; 30 cm around the query grid's centre by default) are dropped
  with a logged warning. If no point is left, a warning is logged and every query point gets
  probabilities (0, 0, 1): "occluded", which the occlusion mask turns into "no observation" instead of
  a crash of the dissection loop.

Shipped weights: ``AttachmentEnsemble.load()`` reads ``scenes/models/attachment_ensemble.pt`` from the
repository root ``Path(bro_console.__file__).parents[1]``, so the package must be used from the
repository (``pip install -e .``); see ``scenes/models/MODEL_CARD.md``.

File format (``save``/``load``): a ``torch.save`` dict with ``format`` (str), ``model_config`` (dict of
:class:`ModelConfig`), ``seeds`` (list of int) and ``state_dict`` (stacked (N_e, ...) tensors);
readable with ``torch.load(path, weights_only=True)``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

import bro_console
from bro_console.perception.model import N_CLASSES, OCCLUDED, AttachmentNet, ModelConfig

LOG = logging.getLogger(__name__)

FORMAT = "bro-console-attachment-ensemble/1"
SHIPPED_PATH = Path(bro_console.__file__).resolve().parents[1] / "scenes" / "models" / "attachment_ensemble.pt"
_SUBSAMPLE_SEED = 0


def _check_points(name: str, value: np.ndarray | torch.Tensor) -> np.ndarray:
    arr = np.asarray(value.detach().cpu() if isinstance(value, torch.Tensor) else value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is empty: it must hold at least one point")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ValueError(f"{name} has {int(bad.sum())} non-finite rows (first at index {int(np.argmax(bad))})")
    return arr


def subsample_cloud(cloud: np.ndarray, n_points: int) -> np.ndarray:
    """At most ``n_points`` points of ``cloud`` (n, 3), chosen independently of the points' order.

    The cloud is sorted lexicographically (x, then y, then z) and a subset is drawn with a fixed seed.
    """
    if cloud.shape[0] <= n_points:
        return cloud
    order = np.lexsort((cloud[:, 2], cloud[:, 1], cloud[:, 0]))
    pick = np.random.default_rng(_SUBSAMPLE_SEED).choice(cloud.shape[0], n_points, replace=False)
    return cloud[order[np.sort(pick)]]


def workspace_mask(cloud: np.ndarray, query_points: np.ndarray, config: ModelConfig) -> np.ndarray:
    """(n,) bool: cloud points inside the trained workspace (normalised coordinates within the limit)."""
    centre = query_points[:, :2].mean(axis=0)
    rel = np.column_stack([cloud[:, :2] - centre, cloud[:, 2]]) / config.scale_m
    return np.asarray((np.abs(rel) <= config.workspace_limit).all(axis=1))


class AttachmentEnsemble:
    """N_e PointNet attachment classifiers evaluated together.

    Args:
        net: the stacked members.
        logit_noise_std: standard deviation of Gaussian noise added to every logit before the softmax
            (the paper's noise study uses 2.0 on a single member); 0 disables it.
        noise_seed: seed of the noise generator; each ``predict_*`` call draws fresh noise from it.
        device: torch device for the forward pass.
    """

    def __init__(
        self,
        net: AttachmentNet,
        *,
        logit_noise_std: float = 0.0,
        noise_seed: int = 0,
        device: str | torch.device = "cpu",
    ):
        if logit_noise_std < 0 or not np.isfinite(logit_noise_std):
            raise ValueError(f"logit_noise_std must be finite and >= 0, got {logit_noise_std}")
        self.net = net.to(device).eval()
        self.logit_noise_std = float(logit_noise_std)
        self.noise_seed = int(noise_seed)
        self.device = torch.device(device)
        self._noise_rng = np.random.default_rng(noise_seed)

    def reseed_noise(self, seed: int | list[int]) -> None:
        """Restart the logit-noise generator from ``seed`` (the loop does so every step, so a resumed
        run draws the same noise as an uninterrupted one)."""
        self._noise_rng = np.random.default_rng(seed)

    @property
    def n_members(self) -> int:
        return self.net.n_members

    @property
    def config(self) -> ModelConfig:
        return self.net.config

    # ---- persistence -------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the weights (format in the module docstring); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": FORMAT,
            "model_config": self.config.to_dict(),
            "seeds": list(self.net.seeds),
            "state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()},
        }
        tmp = path.with_name(path.name + ".tmp")
        torch.save(payload, tmp)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path | None = None, **kwargs) -> "AttachmentEnsemble":
        """Load an ensemble; with no path, the shipped one (``scenes/models/attachment_ensemble.pt``).

        Keyword arguments go to the constructor (``logit_noise_std``, ``noise_seed``, ``device``).
        """
        path = SHIPPED_PATH if path is None else Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"no ensemble weights at {path}"
                + (" (the shipped weights live in the repository: install bro-console with pip install -e .)"
                   if path == SHIPPED_PATH else "")
            )
        payload = torch.load(path, map_location="cpu", weights_only=True)
        if payload.get("format") != FORMAT:
            raise ValueError(f"{path} is not a {FORMAT} file (format={payload.get('format')!r})")
        net = AttachmentNet(ModelConfig.from_dict(payload["model_config"]), payload["seeds"])
        net.load_state_dict(payload["state_dict"])
        return cls(net, **kwargs)

    def member(self, index: int) -> "AttachmentEnsemble":
        """A one-member ensemble holding member ``index`` (e.g. for the single-classifier noise study)."""
        return self.subset([index])

    def subset(self, members: list[int]) -> "AttachmentEnsemble":
        """An ensemble of the chosen members, with this ensemble's noise settings and device."""
        return AttachmentEnsemble(
            self.net.subset(list(members)),
            logit_noise_std=self.logit_noise_std,
            noise_seed=self.noise_seed,
            device=self.device,
        )

    # ---- inference ---------------------------------------------------------------------------
    def predict_logits(self, cloud: np.ndarray, query_points: np.ndarray) -> np.ndarray:
        """Logits of every member.

        Args:
            cloud: (n, 3) float, metres, scene frame (the partial point cloud P).
            query_points: (N, 3) float, metres, scene frame, on the surface z = 0 (the grid Q).

        Returns:
            (N_e, N, 3) float64 logits (with the configured logit noise added).
        """
        cloud = _check_points("cloud", cloud)
        query_points = _check_points("query_points", query_points)
        inside = workspace_mask(cloud, query_points, self.config)
        if not inside.all():
            LOG.warning(
                "cloud: %d of %d points lie outside the trained workspace (|x|, |y|, |z| <= %.2f m around the "
                "query grid's centre); they are ignored",
                int((~inside).sum()), cloud.shape[0], self.config.workspace_limit * self.config.scale_m,
            )
            cloud = cloud[inside]
        if cloud.shape[0] == 0:
            LOG.warning("cloud: no point inside the trained workspace; every query point is reported occluded")
            logits = np.full((self.n_members, query_points.shape[0], N_CLASSES), -1e4)
            logits[..., OCCLUDED] = 0.0
            return logits
        cloud = subsample_cloud(cloud, self.config.n_points)
        global_cloud = subsample_cloud(cloud, self.config.global_points)
        with torch.inference_mode():
            c, g, q = (torch.as_tensor(a, dtype=torch.float32, device=self.device).unsqueeze(0)
                       for a in (cloud, global_cloud, query_points))
            logits = self.net(c, q, shared=True, global_cloud=g)[:, 0].double().cpu().numpy()
        if self.logit_noise_std > 0:
            logits = logits + self._noise_rng.normal(0.0, self.logit_noise_std, size=logits.shape)
        return logits

    def predict_proba(self, cloud: np.ndarray, query_points: np.ndarray) -> np.ndarray:
        """Class probabilities mu_theta_j(q, P) of every member: (N_e, N, 3) float64 (rows sum to 1).

        Arguments as in :meth:`predict_logits`.
        """
        logits = self.predict_logits(cloud, query_points)
        logits = logits - logits.max(axis=-1, keepdims=True)
        p = np.exp(logits)
        return p / p.sum(axis=-1, keepdims=True)
