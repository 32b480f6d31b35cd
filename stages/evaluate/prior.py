"""The GNSS prior's figures from a poses table: how often it gated the search, recall with and without it,
and the GNSS-only error (the baseline a pose estimate must beat)."""
from __future__ import annotations

import numpy as np
import pyarrow as pa


def _col(table: pa.Table, name: str) -> np.ndarray:
    return np.asarray([np.nan if v is None else v for v in table.column(name).to_pylist()], np.float64)


def prior_summary(table: pa.Table, threshold_m: float) -> dict | None:
    """``gnss_prior`` section of metrics.json, or None when the file has no GNSS columns (or no fix)."""
    if "gnss_x" not in table.column_names or table.num_rows == 0:
        return None
    gnss_err = _col(table, "gnss_error_m")
    used = np.asarray([bool(v) for v in table.column("prior_used").to_pylist()])
    if not np.isfinite(_col(table, "gnss_x")).any():
        return None
    nearest = _col(table, "gt_nearest_map_m")
    evaluable = np.isfinite(nearest) & (nearest <= threshold_m)
    err = _col(table, "error_m")
    out = {"queries": int(table.num_rows), "prior_used": int(used.sum()),
           "prior_used_share": float(used.mean()),
           "gnss_median_error_m": _median(gnss_err), "estimate_median_error_m": _median(err),
           "gnss_p95_error_m": _pct(gnss_err, 95), "estimate_p95_error_m": _pct(err, 95)}
    if evaluable.any():
        out["evaluable"] = int(evaluable.sum())
        out["recall@1_estimate"] = float((err[evaluable] <= threshold_m).mean())
        if "image_error_m" in table.column_names and table.column("image_error_m").null_count < table.num_rows:
            out["recall@1_image_with_prior"] = float((_col(table, "image_error_m")[evaluable] <= threshold_m).mean())
        noprior = _col(table, "noprior_error_m")
        if np.isfinite(noprior).any():
            out["recall@1_image_without_prior"] = float((noprior[evaluable] <= threshold_m).mean())
        out["recall@1_gnss_only"] = float((gnss_err[evaluable] <= threshold_m).mean())
    return out


def _median(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.median(a)) if len(a) else None


def _pct(a: np.ndarray, p: float) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.percentile(a, p)) if len(a) else None
