"""The study's figures (matplotlib, Agg backend, PNG), laid out like the paper's.

* ``auprc_per_step.png``: AUPRC of mu_f per step, mean and 95 % t-interval over trials, one panel per
  primitive, methods overlaid (the paper's acquisition figure).
* ``noise_study.png``: single noisy member, SBHM map vs the raw classifier (hard class and soft
  p(attached)) over the classifier's non-occluded points (top) and the ray-cast visible points (bottom),
  over the dissections still running at each step (the paper's classifier-noise figure).
* ``incision_accuracy.png``: incision accuracy per primitive and method (mean, 95 % interval), against
  the discs attached at each step (left) and every original disc (right), with the paper's value per
  primitive as a line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bro_console.core.acquisition import ACQUISITIONS
from bro_console.experiments.analysis import Interval, Study
from bro_console.experiments.config import NOISE_METHOD

PAPER_INCISION_ACCURACY = {"box": 0.549, "cylinder": 0.681, "ellipsoid": 0.760}
_COLOURS = {name: spec.colour for name, spec in ACQUISITIONS.items()}  # the acquisition registry's colours


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _band(ax, intervals: list[Interval], label: str, colour: str | None) -> None:
    steps = np.arange(len(intervals))
    mean = np.array([i.mean for i in intervals])
    ax.plot(steps, mean, label=label, color=colour)
    ax.fill_between(steps, [i.lo for i in intervals], [i.hi for i in intervals], color=colour, alpha=0.2, lw=0)


def _panels(plt, n: int, steps: int):
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.4), squeeze=False, sharey=True)
    for ax in axes[0]:
        ax.set_xlim(0, max(steps - 1, 1))
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    return fig, axes[0]


def _scene_title(scene: str, study: Study, method: str) -> str:
    return f"{Path(scene).stem.upper()} (n = {len(study.trials(scene, method))})"


def auprc_figure(study: Study, methods: list[str], path: Path) -> Path:
    plt = _pyplot()
    fig, axes = _panels(plt, len(study.scenes), study.steps)
    for ax, scene in zip(axes, study.scenes):
        for method in methods:
            if study.trials(scene, method):
                _band(ax, study.per_step(scene, method, "auprc"), method.upper(), _COLOURS.get(method))
        ax.set_title(_scene_title(scene, study, methods[0]))
        ax.set_xlabel("step")
        ax.set_ylim(0.0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("AUPRC of the SBHM map")
    axes[-1].legend(loc="lower right", fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def noise_figure(study: Study, path: Path) -> Path:
    """Top row over the classifier's non-occluded points, bottom row over the ray-cast visible points:
    the SBHM map, the hard raw label and the soft raw p(attached), per step over the running dissections."""
    from matplotlib.ticker import MaxNLocator

    plt = _pyplot()
    n = len(study.scenes)
    fig, axes = plt.subplots(2, n, figsize=(4.2 * n, 6.4), squeeze=False, sharey=True)
    curves = (("SBHM map", "tab:blue"), ("raw class (hard)", "tab:gray"), ("raw p(attached) (soft)", "tab:orange"))
    rows = (("classifier's non-occluded points", ("auprc_visible", "auprc_raw", "auprc_raw_soft")),
            ("ray-cast visible points", ("auprc_visible_truth", "auprc_raw_truth", "auprc_raw_soft_truth")))
    for (points, columns), row in zip(rows, axes):
        for ax, scene in zip(row, study.scenes):
            if study.trials(scene, NOISE_METHOD):
                for column, (label, colour) in zip(columns, curves):
                    _band(ax, study.per_step(scene, NOISE_METHOD, column, True), label, colour)
            ax.set_title(f"{_scene_title(scene, study, NOISE_METHOD)}, {points}", fontsize="small")
            ax.set_xlim(0, max(study.steps - 1, 1))
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_ylim(0.0, 1.02)
            ax.grid(alpha=0.3)
        row[0].set_ylabel("AUPRC")
    for ax in axes[1]:
        ax.set_xlabel("step")
    axes[0][-1].legend(loc="upper right", fontsize="small")
    fig.suptitle("single member, logit noise std 2", fontsize="medium")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def incision_figure(study: Study, methods: list[str], path: Path) -> Path:
    """Two panels: accuracy against the discs attached at each step, and against every original disc."""
    plt = _pyplot()
    width_in = 1.2 + 1.1 * len(study.scenes) * len(methods) / 2
    fig, axes = plt.subplots(1, 2, figsize=(1.3 * width_in, 3.6), squeeze=False, sharey=True)
    width = 0.8 / len(methods)
    panels = (("incision_accuracy", "against discs attached at the step"),
              ("incision_accuracy_any_disc", "against any original disc"))
    for ax, (column, title) in zip(axes[0], panels):
        for k, method in enumerate(methods):
            summaries = [study.summary(scene, method, column) for scene in study.scenes]
            x = np.arange(len(study.scenes)) + (k - (len(methods) - 1) / 2) * width
            mean = np.array([s.mean for s in summaries])
            err = np.array([[s.mean - s.lo for s in summaries], [s.hi - s.mean for s in summaries]])
            ax.bar(x, np.nan_to_num(mean), width, yerr=np.nan_to_num(err), capsize=2, label=method.upper(),
                   color=_COLOURS.get(method, "tab:purple"))
        for i, scene in enumerate(study.scenes):
            paper = PAPER_INCISION_ACCURACY.get(Path(scene).stem)
            if paper is not None:
                ax.hlines(paper, i - 0.45, i + 0.45, colors="black", linestyles="--",
                          label="paper" if i == 0 else None)
        ax.set_xticks(np.arange(len(study.scenes)), [Path(s).stem.upper() for s in study.scenes])
        ax.set_ylim(0.0, 1.25)
        ax.set_yticks(np.linspace(0.0, 1.0, 6))
        ax.set_title(title, fontsize="small")
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("incision accuracy (radius + 5 mm)")
    axes[0][0].legend(fontsize="x-small", ncol=len(methods) + 1, loc="upper center", columnspacing=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
