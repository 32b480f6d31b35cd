"""PNG plots of an evaluation (matplotlib, Agg backend: no display needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.io.atomic import atomic_path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_recall_curve(metrics: dict, path: Path) -> None:
    """recall@N against N, one line per protocol."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
    lines = [(p, r, "-") for p, r in metrics["protocols"].items()]
    lines += [(f"{p}, each image alone", r, "--") for p, r in metrics.get("image_only", {}).items()]
    drawn = 0
    for proto, res, style in lines:
        curve = res.get("recall_curve") or []
        if curve:
            ax.plot(np.arange(1, len(curve) + 1), np.asarray(curve) * 100, style, marker="o", ms=3, label=proto)
            drawn += 1
    ax.set_xlabel("N (top-N matches)")
    ax.set_ylabel(f"recall@N within {metrics['threshold_m']:g} m (%)")
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend(loc="lower right")
    else:  # no query had a map keyframe within the threshold: say so on the plot instead of an empty legend
        ax.text(0.5, 0.5, "no evaluable queries", transform=ax.transAxes, ha="center", va="center")
    ax.set_title(f"map {metrics.get('map_name')} {metrics.get('map_version')}")
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def plot_trajectory(gt_xy: np.ndarray, correct: np.ndarray, evaluable: np.ndarray, map_xy: np.ndarray | None,
                    path: Path, threshold_m: float) -> None:
    """Query ground-truth positions coloured green (correct@1) / red (wrong) / grey (not evaluable)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    if map_xy is not None and len(map_xy):
        ax.plot(map_xy[:, 0], map_xy[:, 1], ".", color="0.75", ms=2, label="matched keyframes")
    ok = evaluable & correct
    bad = evaluable & ~correct
    ax.scatter(gt_xy[~evaluable, 0], gt_xy[~evaluable, 1], s=6, c="0.5", label="not evaluable")
    ax.scatter(gt_xy[ok, 0], gt_xy[ok, 1], s=8, c="tab:green", label=f"correct@1 ({ok.sum()})")
    ax.scatter(gt_xy[bad, 0], gt_xy[bad, 1], s=8, c="tab:red", label=f"wrong ({bad.sum()})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"queries, top-1 within {threshold_m:g} m")
    fig.tight_layout()
    with atomic_path(Path(path)) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
