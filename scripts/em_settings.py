"""EM settings of the SBHM update on step-0 loop data: AUPRC, Brier score, reliability, iterations, time (issue 21).

Reads the data sets of ``scripts/em_step0_data.py`` (one step-0 update per (split, primitive, trial)) and runs
every setting of :data:`SETTINGS` on each, from a fresh map (the step-0 update of a dissection). Metrics over all
query points against the simulator's y_0: AUPRC (the paper's metric), Brier score mean (p - y)^2, the evidence
lower bound of the committed posterior, EM iterations, whether the tolerance stopped the EM, wall time (one BLAS
thread). "evidence" picks, per data set, the prior variance of the converged settings with the largest bound
(type-II maximum likelihood on the bound; no labels of y_0 are used).

Results are cached per data set (``--cache``), so an interrupted run resumes. Writes the Markdown table and the
reliability figure.

Run: ``python scripts/em_settings.py --data /work/results/em_step0 --cache /work/results/em_settings
--markdown /tmp/em_table.md --figure docs/results/em_settings_reliability.png --trials 10``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from bro_console.core.metrics import auprc
from bro_console.core.sbhm import SBHM

PRIMITIVES = ("box", "cylinder", "ellipsoid")
SPLITS = ("choose", "test")
CONVERGED_TOL = 1e-3
CONVERGED_MAX = 500


@dataclass(frozen=True)
class Setting:
    name: str
    prior_variance: float
    iterations: int
    tol: float | None = None
    accelerate: bool = False


SETTINGS = (
    Setting("paper: 20 it, prior 1e4", 1e4, 20),
    Setting("200 it, prior 1e4", 1e4, 200),
    Setting("20 it, prior 1", 1.0, 20),
    *(Setting(f"converged, prior {pv:g}", pv, CONVERGED_MAX, CONVERGED_TOL, True) for pv in (0.1, 0.3, 1.0, 3.0)),
)
CONVERGED = tuple(s for s in SETTINGS if s.tol is not None)
EVIDENCE = "evidence-chosen prior, converged"


def load(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    z = np.load(path)
    points = np.repeat(z["points"], z["total"], axis=0)
    labels = np.concatenate([np.r_[np.ones(o), np.zeros(t - o)] for o, t in zip(z["ones"], z["total"])])
    return z["query_points"], points, labels, z["truth"].astype(np.int64)


def run_one(setting: Setting, path: Path) -> dict:
    queries, points, labels, truth = load(path)
    sbhm = SBHM(queries, prior_variance=setting.prior_variance)
    start = time.perf_counter()
    result = sbhm.update(points, labels, n_iter=setting.iterations, tol=setting.tol, accelerate=setting.accelerate)
    seconds = time.perf_counter() - start
    mu = sbhm.predict_mean(queries)
    return {"auprc": auprc(truth, mu), "brier": float(np.mean((mu - truth) ** 2)), "bound": result.bound,
            "iterations": result.iterations, "converged": result.converged, "dxi": result.max_xi_change,
            "seconds": seconds, "mu": mu.tolist(), "truth": truth.tolist()}


def evaluate(data: Path, cache: Path, trials: int) -> dict[str, dict[str, dict]]:
    """{dataset stem: {setting name: metrics}}, computed or read from the cache."""
    cache.mkdir(parents=True, exist_ok=True)
    paths = [data / f"{split}-{p}-{t:03d}.npz" for t in range(trials) for split in SPLITS for p in PRIMITIVES]
    paths = [p for p in paths if p.exists()]
    out: dict[str, dict[str, dict]] = {}
    with threadpool_limits(1):
        for path in tqdm(paths, desc="EM settings"):
            stored = cache / f"{path.stem}.json"
            if stored.exists():
                out[path.stem] = json.loads(stored.read_text())
                continue
            runs = {s.name: run_one(s, path) for s in SETTINGS}
            stored.write_text(json.dumps(runs))
            out[path.stem] = runs
    for runs in out.values():
        best = max(CONVERGED, key=lambda s: runs[s.name]["bound"])
        runs[EVIDENCE] = {**runs[best.name], "chosen_prior": best.prior_variance}
    return out


def table(results: dict[str, dict[str, dict]], split: str) -> list[str]:
    names = [s.name for s in SETTINGS] + [EVIDENCE]
    lines = [f"### {split} scenes ({'prior chosen here' if split == 'choose' else 'held out'})", "",
             "| primitive | setting | n | AUPRC | Brier | bound (ELBO) | EM iterations | stopped by tol | s / update |",
             "|---|---|---|---|---|---|---|---|---|"]
    for primitive in PRIMITIVES:
        runs = [r for stem, r in sorted(results.items()) if stem.startswith(f"{split}-{primitive}-")]
        for name in names:
            rows = [r[name] for r in runs]
            if not rows:
                continue
            mean = lambda key: float(np.mean([row[key] for row in rows]))  # noqa: E731
            extra = ""
            if name == EVIDENCE:
                chosen = [row["chosen_prior"] for row in rows]
                extra = " (chose " + ", ".join(f"{v:g}: {chosen.count(v)}" for v in sorted(set(chosen))) + ")"
            lines.append(f"| {primitive} | {name}{extra} | {len(rows)} | {mean('auprc'):.3f} | {mean('brier'):.4f} | "
                         f"{mean('bound'):.1f} | {mean('iterations'):.0f} | {sum(row['converged'] for row in rows)} / {len(rows)} | "
                         f"{mean('seconds'):.2f} |")
    return lines + [""]


def paired(results: dict[str, dict[str, dict]], split: str, a: str, b: str) -> list[str]:
    """Paired mean difference a - b of AUPRC and Brier with a 95 % t interval, per primitive."""
    from scipy import stats

    lines = [f"Paired differences on the {split} scenes, ``{a}`` minus ``{b}`` (mean [95 % t]):", ""]
    for primitive in PRIMITIVES:
        runs = [r for stem, r in sorted(results.items()) if stem.startswith(f"{split}-{primitive}-")]
        parts = []
        for key in ("auprc", "brier"):
            d = np.array([r[a][key] - r[b][key] for r in runs])
            if len(d) < 2:
                continue
            half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
            parts.append(f"{key} {d.mean():+.3f} [{d.mean() - half:+.3f}, {d.mean() + half:+.3f}]")
        lines.append(f"- {primitive} (n = {len(runs)}): " + "; ".join(parts))
    return lines + [""]


def reliability_figure(results: dict[str, dict[str, dict]], names: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.linspace(0.0, 1.0, 11)
    fig, axes = plt.subplots(1, 3, figsize=(12, 4), sharey=True)
    for ax, primitive in zip(axes, PRIMITIVES):
        runs = [r for stem, r in sorted(results.items()) if stem.startswith(f"test-{primitive}-")]
        ax.plot([0, 1], [0, 1], color="0.7", lw=1, label="calibrated")
        for name in names:
            mu = np.concatenate([r[name]["mu"] for r in runs])
            truth = np.concatenate([r[name]["truth"] for r in runs])
            which = np.clip(np.digitize(mu, edges) - 1, 0, 9)
            filled = [k for k in range(10) if np.any(which == k)]
            ax.plot([mu[which == k].mean() for k in filled], [truth[which == k].mean() for k in filled], "o-",
                    ms=4, label=name)
        ax.set_title(f"{primitive} (held-out step 0, {len(runs)} scenes)")
        ax.set_xlabel("predicted p(attached), bin mean")
    axes[0].set_ylabel("fraction attached")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def trace_figure(path_in: Path, path_out: Path, iterations: int = 300) -> list[str]:
    """ELBO and ||m|| per EM iteration on one data set: plain EM under priors 1e4 and 1, and SQUAREM."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    queries, points, labels, _ = load(path_in)
    fig, (ax_bound, ax_norm) = plt.subplots(1, 2, figsize=(11, 4))
    lines = [f"EM traces on `{path_in.stem}` ({iterations} iterations at most):", ""]
    with threadpool_limits(1):
        for prior, accelerate in ((1e4, False), (1e4, True), (1.0, False), (1.0, True)):
            result = SBHM(queries, prior_variance=prior).update(points, labels, n_iter=iterations,
                                                                 tol=1e-3 if accelerate else None, accelerate=accelerate)
            label = f"prior {prior:g}, {'SQUAREM, tol 1e-3' if accelerate else 'plain EM'}"
            ax_bound.plot(np.arange(1, result.iterations + 1), result.elbo, label=label)
            ax_norm.plot(np.arange(1, result.iterations + 1), result.mean_norm, label=label)
            lines.append(f"- {label}: {result.iterations} iterations, final bound {result.bound:.1f}, "
                         f"||m|| after 20 {result.mean_norm[min(19, result.iterations - 1)]:.1f}, at the end "
                         f"{result.mean_norm[-1]:.1f}, last max |dxi| {result.max_xi_change:.1e}")
    ax_bound.set_xscale("log")
    ax_bound.set_ylim(bottom=-1600.0)
    ax_bound.set_xlabel("EM iteration")
    ax_bound.set_ylabel("evidence lower bound")
    ax_norm.set_xscale("log")
    ax_norm.set_yscale("log")
    ax_norm.set_xlabel("EM iteration")
    ax_norm.set_ylabel("||m|| (posterior mean weights)")
    ax_bound.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path_out, dpi=110)
    return lines + [""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--cache", type=Path, required=True)
    parser.add_argument("--markdown", type=Path, required=True)
    parser.add_argument("--figure", type=Path, required=True)
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--trace-figure", type=Path, default=None, help="also plot ELBO / ||m|| traces on one box data set")
    args = parser.parse_args()
    results = evaluate(args.data, args.cache, args.trials)
    lines = table(results, "choose") + table(results, "test")
    lines += paired(results, "test", "converged, prior 1", SETTINGS[0].name)
    lines += paired(results, "test", SETTINGS[1].name, SETTINGS[0].name)
    if args.trace_figure is not None:
        lines += trace_figure(args.data / "choose-box-000.npz", args.trace_figure)
    args.markdown.write_text("\n".join(lines) + "\n")
    reliability_figure(results, [SETTINGS[0].name, SETTINGS[1].name, "converged, prior 1"], args.figure)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
