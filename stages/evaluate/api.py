"""The evaluate stage as one call: a poses file in, metrics.json and plots out, a result naming them.

``evaluate(EvaluatePaths(poses, out_dir), threshold_m)`` computes recall@1/5/10/1 % within
``threshold_m`` per protocol (smoothed and each image alone), the 5-50 m sweep, the heading split and the
GNSS prior's rows (stages/evaluate/run.py), writes ``metrics.json`` atomically, the recall curve and the
trajectory plot. Never prints.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from pathlib import Path

from schemas.errors import ConfigError


@dataclass(frozen=True)
class EvaluatePaths:
    """What the stage reads and writes."""

    poses: Path  # poses.parquet from localize
    out_dir: Path  # folder for metrics.json, recall_at_n.png, trajectory.png


@dataclass
class EvaluateResult:
    """What ``evaluate`` wrote, and the metrics (the content of metrics.json)."""

    metrics: dict
    metrics_json: Path
    recall_plot: Path
    trajectory_plot: Path


def check_threshold_m(threshold_m: float) -> None:
    """A match threshold is a finite distance > 0 m (inf would count every query in; ConfigError)."""
    if not (math.isfinite(threshold_m) and threshold_m > 0):
        raise ConfigError(f"--threshold-m must be a finite distance > 0 m, got {threshold_m}")


def evaluate(paths: EvaluatePaths, threshold_m: float = 10.0) -> EvaluateResult:
    """Evaluate ``paths.poses`` against its ground truth into ``paths.out_dir``."""
    import numpy as np

    from stages.evaluate.plots import plot_recall_curve, plot_trajectory
    from stages.evaluate.run import correct_mask, evaluate_table, query_arrays
    from stages.io.atomic import atomic_path, write_json_atomic
    from stages.localize.poses_io import read_poses

    check_threshold_m(threshold_m)
    poses, out_dir = Path(paths.poses), Path(paths.out_dir)
    table = read_poses(poses)
    metrics = evaluate_table(table, threshold_m, where=str(poses))
    out_dir.mkdir(parents=True, exist_ok=True)
    res = EvaluateResult(metrics, out_dir / "metrics.json", out_dir / "recall_at_n.png", out_dir / "trajectory.png")
    a = query_arrays(table)
    correct, evaluable = correct_mask(table, threshold_m)
    have = np.isfinite(a["gt"][:, 0])
    # the three files as one set: each is rendered into its own temp file, and they replace the folder's
    # files only once all three are whole (a failure leaves the previous run's set as it was)
    with contextlib.ExitStack() as files:
        metrics_tmp, recall_tmp, trajectory_tmp = (files.enter_context(atomic_path(p)) for p in
                                                   (res.metrics_json, res.recall_plot, res.trajectory_plot))
        write_json_atomic(metrics_tmp, metrics)
        plot_recall_curve(metrics, recall_tmp)
        plot_trajectory(a["gt"][have][:, :2], correct[have], evaluable[have], a["est"][:, :2], trajectory_tmp,
                        threshold_m)
    return res
