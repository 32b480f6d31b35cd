"""Hand-made poses tables (schemas/poses.py) with known answers."""
from __future__ import annotations

import numpy as np

from schemas.poses import GT_COLS, POSE_COLS
from stages.localize.poses_io import poses_table

FAR = (1000.0, 1000.0, 0.0)


def make_table(queries: list[dict], map_keyframes: int, k: int = 10, map_name: str = "m", version: str = "v0001",
               extra_meta: dict | None = None):
    """``queries``: dicts with gt (xyz or None), topk (list of xyz, padded to k with FAR), nearest (m or None),
    protocol, drive, and optionally margin (the estimate's; null when no query has one)."""
    cols: dict[str, list] = {c: [] for c in ("stamp_ns", "query_index", "frame_index", "drive", *POSE_COLS, "match_id",
                                             "match_drive", "match_keyframe_index", "score", "distance", "topk_ids",
                                             "topk_scores", "topk_x", "topk_y", "topk_z", "map_name", "map_version",
                                             "protocol", *GT_COLS, "error_m", "gt_nearest_map_m")}
    for i, q in enumerate(queries):
        topk = list(q["topk"]) + [FAR] * (k - len(q["topk"]))
        est = topk[0]
        cols["stamp_ns"].append(10**18 + i * 500_000_000)
        cols["query_index"].append(i)
        cols["frame_index"].append(2 * i)
        cols["drive"].append(q.get("drive", "q"))
        for c, v in zip(POSE_COLS, (*est, 0.0, 0.0, 0.0, 1.0)):
            cols[c].append(float(v))
        cols["match_id"].append(i)
        cols["match_drive"].append("m0")
        cols["match_keyframe_index"].append(i)
        cols["score"].append(0.9)
        cols["distance"].append(float(np.sqrt(0.2)))
        cols["topk_ids"].append(list(range(k)))
        cols["topk_scores"].append([0.9 - 0.01 * j for j in range(k)])
        for j, c in enumerate(("topk_x", "topk_y", "topk_z")):
            cols[c].append([float(t[j]) for t in topk])
        cols["map_name"].append(map_name)
        cols["map_version"].append(version)
        cols["protocol"].append(q.get("protocol", "revisit"))
        g = q["gt"]
        for c, v in zip(GT_COLS, (*g, 0.0, 0.0, 0.0, 1.0) if g is not None else (None,) * 7):
            cols[c].append(v)
        cols["error_m"].append(float(np.linalg.norm(np.subtract(est, g))) if g is not None else None)
        cols["gt_nearest_map_m"].append(q.get("nearest"))
    if any("margin" in q for q in queries):
        cols["margin"] = [q.get("margin") for q in queries]
    return poses_table(cols, {"map_name": map_name, "map_version": version, "map_keyframes": map_keyframes, "top_k": k,
                              **(extra_meta or {})})


# Five revisit queries with known answers at 10 m (see test_metrics): one correct at 1, one at 2,
# one only at 6, one with no mapped place within 10 m (nearest 25 m), one without ground truth.
HAND_MADE = [
    {"gt": (0.0, 0.0, 0.0), "topk": [(5.0, 0.0, 0.0)], "nearest": 5.0},
    {"gt": (100.0, 0.0, 0.0), "topk": [(130.0, 0.0, 0.0), (104.0, 0.0, 0.0)], "nearest": 4.0},
    {"gt": (200.0, 0.0, 0.0), "topk": [(300.0, 0.0, 0.0)] * 5 + [(205.0, 0.0, 0.0)], "nearest": 5.0},
    {"gt": (400.0, 0.0, 0.0), "topk": [(420.0, 0.0, 0.0)], "nearest": 25.0},
    {"gt": None, "topk": [(0.0, 0.0, 0.0)], "nearest": None},
]
