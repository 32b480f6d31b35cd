"""Evaluate a poses table: metrics per protocol (revisit / same-traversal) from its own columns."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa

from schemas.errors import InputError
from stages.evaluate.heading import heading_metrics
from stages.evaluate.metrics import SWEEP_THRESHOLDS_M, correct_at, evaluable, evaluate_queries, match_distances
from stages.evaluate.precision import precision_recall
from stages.evaluate.prior import prior_summary
from stages.localize.poses_io import poses_metadata


def _ragged(col: pa.ChunkedArray, k: int) -> np.ndarray:
    """list<float64> column -> (Q, k) array padded with NaN."""
    rows = col.to_pylist()
    out = np.full((len(rows), k), np.nan)
    for i, r in enumerate(rows):
        n = min(k, len(r))
        out[i, :n] = r[:n]
    return out


def has_image_columns(table: pa.Table) -> bool:
    """True when the table holds per-image matches beside a sequence filter's (poses 1.1, ``--sequence``)."""
    return "image_topk_x" in table.column_names and table.num_rows > 0 and table.column("image_topk_x").null_count == 0


def query_arrays(table: pa.Table, prefix: str = "") -> dict[str, np.ndarray]:
    """gt (Q,3) with NaN where missing, topk positions (Q,K,3), nearest-map distance (Q,), protocol, drive.

    ``prefix='image_'`` reads the per-image ranking instead of the estimate's (sequence-filtered tables).
    """
    k = max((len(r) for r in table.column(f"{prefix}topk_ids").to_pylist()), default=0)
    gt = np.stack([np.asarray(table.column(c).to_pylist(), dtype=np.float64) if table.num_rows else np.zeros(0)
                   for c in ("gt_x", "gt_y", "gt_z")], axis=1) if table.num_rows else np.zeros((0, 3))
    topk = np.stack([_ragged(table.column(prefix + c), k) for c in ("topk_x", "topk_y", "topk_z")], axis=2) if table.num_rows else np.zeros((0, k, 3))
    nearest = np.asarray(table.column("gt_nearest_map_m").to_pylist(), dtype=np.float64)
    est = np.stack([np.asarray(table.column(c).to_numpy(), dtype=np.float64) for c in ("x", "y", "z")], axis=1) if table.num_rows else np.zeros((0, 3))
    return {"gt": gt, "topk": topk, "nearest": nearest, "est": est,
            "protocol": np.asarray(table.column("protocol").to_pylist(), dtype=object),
            "drive": np.asarray(table.column("drive").to_pylist(), dtype=object)}


def evaluate_table(table: pa.Table, threshold_m: float = 10.0, thresholds_m=SWEEP_THRESHOLDS_M, where: str = "poses") -> dict:
    """metrics.json content: per protocol and overall, at ``threshold_m`` plus the sweep and curve."""
    meta = poses_metadata(table)
    try:
        map_n = int(meta["map_keyframes"])
    except (KeyError, ValueError):
        raise InputError(f"{where}: no map keyframe count in the file metadata; re-run `modalink localize`") from None
    a = query_arrays(table)
    _check_estimate_is_first_match(a, where)
    if not np.isfinite(a["nearest"]).any():
        raise InputError(f"{where}: no query has ground truth in the map's world frame; nothing to evaluate "
                         "(the query drive needs poses in the map's frame)")
    window = int(meta.get("sequence_window", "0") or 0)
    out = {"map_name": meta.get("map_name"), "map_version": meta.get("map_version"), "map_keyframes": map_n,
           "threshold_m": float(threshold_m), "sequence_window": window,
           # 1.1 files before smoothing existed were filtered causally
           "sequence_mode": (meta.get("sequence_mode") or "causal") if window else "",
           "protocols": _per_protocol(a, map_n, threshold_m, thresholds_m, table)}
    try:
        out["sequence_windows"] = json.loads(meta["sequence_windows"]) if meta.get("sequence_windows") else {}
    except ValueError:
        out["sequence_windows"] = {}  # unreadable per-drive detail: the overall window still stands
    if has_image_columns(table):
        # the same queries ranked by each image alone: what the descriptor does without the filter
        out["image_only"] = _per_protocol(query_arrays(table, "image_"), map_n, threshold_m, thresholds_m, table, "image_")
    prior = prior_summary(table, threshold_m)
    if prior is not None:
        out["gnss_prior"] = prior
    return out


def _check_estimate_is_first_match(a: dict[str, np.ndarray], where: str) -> None:
    """Refuse a table whose estimate (x, y, z) is not its first ranked match: recall is counted from the
    ranking, exports write the estimate, so an edited file would make them disagree."""
    if not len(a["est"]) or a["topk"].shape[1] == 0:
        return
    off = np.abs(a["est"] - a["topk"][:, 0, :])
    with np.errstate(invalid="ignore"):
        bad = ~(off <= 1e-6 * np.maximum(1.0, np.abs(a["est"]))).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{where}: row {i} (and {int(bad.sum()) - 1} more): the estimate x, y, z is not the first "
                         "ranked match's position; the file was edited: re-run `modalink localize`")


def _per_protocol(a: dict[str, np.ndarray], map_n: int, threshold_m: float, thresholds_m, table: pa.Table | None = None,
                  prefix: str = "") -> dict:
    res_all = {}
    for proto in sorted(set(a["protocol"])):
        sel = a["protocol"] == proto
        res = evaluate_queries(a["gt"][sel], a["topk"][sel], a["nearest"][sel], map_n, threshold_m, thresholds_m)
        res["drives"] = sorted(set(a["drive"][sel]))
        if table is not None:  # split by heading against the map (same direction, opposite, crossing)
            res["heading"] = heading_metrics(table, a, sel, map_n, threshold_m, prefix)
            pr = margin_precision(table, a, sel, threshold_m, prefix)
            if pr is not None:
                res["precision"] = pr
        res_all[proto] = res
    return res_all


def margin_precision(table: pa.Table, a: dict[str, np.ndarray], sel: np.ndarray, threshold_m: float,
                     prefix: str = "") -> dict | None:
    """Precision-recall of the rows ``sel`` ranked by their ``margin`` (stages/evaluate/precision.py);
    None for files without margins (poses < 1.4). Rows without ground truth are left out."""
    name = f"{prefix}margin"
    if name not in table.column_names or table.column(name).null_count == table.num_rows:
        return None
    margin = np.asarray(table.column(name).to_pylist(), dtype=np.float64)  # nulls -> NaN: never accepted
    judged = sel & np.isfinite(a["nearest"])
    correct = correct_at(match_distances(a["gt"][judged], a["topk"][judged, :1]), 1, threshold_m)
    return precision_recall(margin[judged], correct, int(evaluable(a["nearest"][judged], threshold_m).sum()))


def correct_mask(table: pa.Table, threshold_m: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """(correct@1, evaluable) per row, for the trajectory plot."""
    a = query_arrays(table)
    dist = match_distances(a["gt"], a["topk"])
    return correct_at(dist, 1, threshold_m), evaluable(a["nearest"], threshold_m)
