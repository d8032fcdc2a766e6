"""PNG plots of a comparison: HV box plots, convergence, front projections, parallel coordinates."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from sim_client.layout import OBJECTIVES


def _by_algo(results: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        out.setdefault(r["algorithm"], []).append(r)
    return dict(sorted(out.items(), key=lambda kv: -np.mean([r["metrics"]["hypervolume"] for r in kv[1]])))


def write_plots(results: list[dict[str, Any]], out_dir: Path) -> None:
    if not results:
        return
    groups = _by_algo(results)
    colors = {a: plt.cm.tab10(i % 10) for i, a in enumerate(groups)}

    fig, ax = plt.subplots(figsize=(9, 4.5))
    data = [[r["metrics"]["hypervolume"] for r in runs] for runs in groups.values()]
    ax.boxplot(data, tick_labels=list(groups), showmeans=True)
    for i, vals in enumerate(data, start=1):
        ax.scatter(np.full(len(vals), i), vals, s=12, color="k", zorder=3)
    ax.set_ylabel("hypervolume")
    ax.set_title("Hypervolume over seeds (higher is better)")
    ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(out_dir / "hv_boxplot.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4.5))
    for algo, runs in groups.items():
        curves = [c for r in runs if (c := r.get("hv_curve"))]
        for j, curve in enumerate(curves):
            ax.plot(
                [c["ticks"] for c in curve],
                [c["hv"] for c in curve],
                color=colors[algo],
                alpha=0.7,
                label=algo if j == 0 else None,
            )
    ax.set_xlabel("environment ticks (20 Hz)")
    ax.set_ylabel("training-time hypervolume")
    ax.set_title("Convergence (each algorithm's own training-time estimate)")
    if ax.get_legend_handles_labels()[0]:  # a constant controller has no curve
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "convergence.png", dpi=120)
    plt.close(fig)

    pairs = [("throughput", "energy"), ("cycle_time", "precision"), ("throughput", "safety"), ("energy", "wear")]
    fig, axes = plt.subplots(1, len(pairs), figsize=(4 * len(pairs), 4))
    for ax, (a, b) in zip(axes, pairs, strict=True):
        ia, ib = OBJECTIVES.index(a), OBJECTIVES.index(b)
        for algo, runs in groups.items():
            pts = np.concatenate([np.array(r["front"]["points"]) for r in runs])
            ax.scatter(pts[:, ia], pts[:, ib], s=10, color=colors[algo], alpha=0.6, label=algo)
        ax.set_xlabel(a)
        ax.set_ylabel(b)
    axes[0].legend(fontsize=7)
    fig.suptitle("Evaluated fronts, 2-D projections (all seeds)")
    fig.tight_layout()
    fig.savefig(out_dir / "front_projections.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4.5))
    x = np.arange(len(OBJECTIVES))
    for algo, runs in groups.items():
        pts = np.concatenate([np.array(r["front"]["points"]) for r in runs])
        for k, p in enumerate(pts):
            ax.plot(x, p, color=colors[algo], alpha=0.25, lw=0.8, label=algo if k == 0 else None)
    for xi in x:
        ax.axvline(float(xi), color="0.85", lw=0.5, zorder=0)
    ax.set_xticks(x, OBJECTIVES)
    ax.set_ylim(0, 1)
    ax.set_ylabel("score")
    ax.set_title("Parallel coordinates of every evaluated point")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(out_dir / "parallel_coordinates.png", dpi=120)
    plt.close(fig)
