"""Recall and heading-correct rate split by the query's heading relative to the mapped drive.

Each query's ``gt_heading_to_map_deg`` (poses 1.2) is the angle between its true heading and the heading
of the real camera (view 0) of the map keyframe nearest to its true position. The splits:

* **same direction**: < 45 deg (the car retraces the mapped drive),
* **opposite**: > 135 deg (the street driven the other way),
* **crossing**: the rest (a crossing street, a turn).

A query is **heading-correct** when its estimated heading is within 45 deg of the true one
(``heading_error_deg`` < 45). Rates are over the evaluable queries (ground truth and a map keyframe within
the threshold, as recall) that have a heading; poses files before 1.2 have none: their rows are left out
of these figures, with a note.
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from stages.evaluate.metrics import evaluable, match_distances, recall_table
from stages.localize.heading import HEADING_CORRECT_DEG

SPLITS = ("same direction", "opposite", "crossing")
SAME_BELOW_DEG = 45.0
OPPOSITE_ABOVE_DEG = 135.0


def split_of(rel_deg: np.ndarray) -> np.ndarray:
    """(Q,) split name of each relative heading (deg, [0, 180]); '' where it is unknown (NaN)."""
    rel = np.asarray(rel_deg, np.float64)
    out = np.full(len(rel), "", dtype=object)
    known = np.isfinite(rel)
    out[known & (rel < SAME_BELOW_DEG)] = SPLITS[0]
    out[known & (rel > OPPOSITE_ABOVE_DEG)] = SPLITS[1]
    out[known & (rel >= SAME_BELOW_DEG) & (rel <= OPPOSITE_ABOVE_DEG)] = SPLITS[2]
    return out


def _column(table: pa.Table, name: str) -> np.ndarray | None:
    if name not in table.column_names:
        return None
    return np.asarray([np.nan if v is None else v for v in table.column(name).to_pylist()], np.float64)


def _rate(error_deg: np.ndarray, sel: np.ndarray) -> float | None:
    """Share of ``sel`` rows whose heading error is < 45 deg (None when no row of ``sel`` has one)."""
    e = error_deg[sel]
    e = e[np.isfinite(e)]
    return float(np.mean(e < HEADING_CORRECT_DEG)) if len(e) else None


def heading_metrics(table: pa.Table, a: dict[str, np.ndarray], rows: np.ndarray, map_n: int, threshold_m: float,
                    prefix: str = "") -> dict:
    """The heading figures of the ``rows`` (bool mask) of a poses table whose arrays ``a`` come from query_arrays.

    ``prefix='image_'``: the per-image matches' heading errors (the split is the query's, the same).
    """
    rel = _column(table, "gt_heading_to_map_deg")
    err = _column(table, f"{prefix}heading_error_deg")
    if rel is None or err is None:
        return {"note": "this poses file predates heading columns (poses < 1.2); its rows are left out of the "
                        "heading figures: re-run `modalink localize` for them"}
    rel, err = rel[rows], err[rows]
    dist = match_distances(a["gt"][rows], a["topk"][rows])
    nearest = a["nearest"][rows]
    ok = evaluable(nearest, threshold_m)
    split = split_of(rel)
    out: dict = {"heading_correct": _rate(err, ok), "without_heading": int((ok & (split == "")).sum()),
                 "splits": {}}
    for name in SPLITS:
        sel = split == name
        r = recall_table(dist[sel], nearest[sel], map_n, threshold_m)
        r["heading_correct"] = _rate(err, sel & ok)
        out["splits"][name] = r
    if out["without_heading"]:
        out["note"] = f"{out['without_heading']} evaluable queries have no heading (left out of the splits)"
    return out
