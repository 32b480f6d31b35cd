"""Place-recognition metrics (pure numpy): recall@N and recall@1 % within a distance threshold.

Definitions (all distances are 3-D Euclidean, metres, in the map's world frame):

* A query is **evaluable** at threshold ``t`` when it has a ground-truth position ``g`` and at least one
  map keyframe lies within ``t`` of ``g`` (``gt_nearest_map_m <= t``). Queries with no ground truth, or
  whose place was never mapped, are excluded from the denominator -- the usual place-recognition
  practice (NetVLAD, PointNetVLAD, ModaLink): no answer could be right for them. Their number is
  reported (``excluded_no_gt``, ``excluded_unmapped``).
* An evaluable query is **correct at N** when any of its N best-scoring matches has a keyframe
  position within ``t`` of ``g``.
* ``recall@N(t) = #correct at N / #evaluable``.
* ``recall@1%`` is recall@N with ``N = max(1, floor(M / 100 + 0.5))`` (M / 100 rounded half up), ``M`` the
  map's keyframe count.
"""
from __future__ import annotations

import numpy as np

from schemas.recall import one_percent_n

RECALL_NS = (1, 5, 10)
SWEEP_THRESHOLDS_M = tuple(float(t) for t in range(5, 55, 5))


def match_distances(gt_xyz: np.ndarray, topk_xyz: np.ndarray) -> np.ndarray:
    """(Q, K) distance of each ranked match from its query's ground truth (NaN where either is missing)."""
    g = np.asarray(gt_xyz, dtype=np.float64)[:, None, :]
    return np.linalg.norm(np.asarray(topk_xyz, dtype=np.float64) - g, axis=2)


def correct_at(dist_qk: np.ndarray, n: int, threshold_m: float) -> np.ndarray:
    """(Q,) bool: any of the first ``n`` matches within ``threshold_m`` (NaN counts as not within)."""
    d = dist_qk[:, :n]
    with np.errstate(invalid="ignore"):
        return np.any(d <= threshold_m, axis=1)


def evaluable(gt_nearest_map_m: np.ndarray, threshold_m: float) -> np.ndarray:
    """(Q,) bool: the query has ground truth and a map keyframe within ``threshold_m`` of it."""
    n = np.asarray(gt_nearest_map_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(n) & (n <= threshold_m)


def recall_table(dist_qk: np.ndarray, gt_nearest_map_m: np.ndarray, map_keyframes: int, threshold_m: float) -> dict:
    """recall@1/5/10/1% at one threshold, with the counts behind them.

    Values are None where the stored top-k list is shorter than N (localize with a larger --top-k).
    """
    valid = evaluable(gt_nearest_map_m, threshold_m)
    k = dist_qk.shape[1] if dist_qk.ndim == 2 else 0
    n_valid = int(valid.sum())
    out: dict = {"threshold_m": float(threshold_m), "queries": int(len(valid)), "evaluable": n_valid,
                 "excluded_no_gt": int((~np.isfinite(np.asarray(gt_nearest_map_m, dtype=np.float64))).sum())}
    out["excluded_unmapped"] = int(len(valid) - n_valid - out["excluded_no_gt"])
    ns = {f"recall@{n}": n for n in RECALL_NS}
    ns["recall@1%"] = one_percent_n(map_keyframes)
    out["one_percent_n"] = ns["recall@1%"]
    for key, n in ns.items():
        if n_valid == 0 or n > k:
            out[key] = None
        else:
            out[key] = float(correct_at(dist_qk, n, threshold_m)[valid].sum() / n_valid)
    return out


def recall_curve(dist_qk: np.ndarray, gt_nearest_map_m: np.ndarray, threshold_m: float) -> list[float]:
    """recall@N for N = 1..K at one threshold (empty when nothing is evaluable)."""
    valid = evaluable(gt_nearest_map_m, threshold_m)
    if not valid.any():
        return []
    with np.errstate(invalid="ignore"):
        hit = (dist_qk[valid] <= threshold_m)
    first = np.cumsum(hit, axis=1) > 0
    return [float(v) for v in first.mean(axis=0)]


def threshold_sweep(dist_qk: np.ndarray, gt_nearest_map_m: np.ndarray, map_keyframes: int,
                    thresholds_m=SWEEP_THRESHOLDS_M) -> list[dict]:
    """:func:`recall_table` at each threshold."""
    return [recall_table(dist_qk, gt_nearest_map_m, map_keyframes, t) for t in thresholds_m]


def evaluate_queries(gt_xyz: np.ndarray, topk_xyz: np.ndarray, gt_nearest_map_m: np.ndarray, map_keyframes: int,
                     threshold_m: float = 10.0, thresholds_m=SWEEP_THRESHOLDS_M) -> dict:
    """All metrics of one set of queries: the table at ``threshold_m``, the curve and the sweep."""
    dist = match_distances(gt_xyz, topk_xyz) if len(gt_xyz) else np.zeros((0, topk_xyz.shape[1] if topk_xyz.ndim == 3 else 0))
    out = recall_table(dist, gt_nearest_map_m, map_keyframes, threshold_m)
    out["recall_curve"] = recall_curve(dist, gt_nearest_map_m, threshold_m)
    out["sweep"] = threshold_sweep(dist, gt_nearest_map_m, map_keyframes, thresholds_m)
    return out
