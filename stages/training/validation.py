"""Validation of a training run: held-out runs of keyframes and recall@1 of camera images against depth images."""
from __future__ import annotations

import numpy as np

from stages.training.dataset import KeyframeStore


def split_validation(store: KeyframeStore, fraction: float, block: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) indices: per drive, runs of ``block`` consecutive keyframes, every ~1/fraction-th run held out."""
    if fraction <= 0:
        return np.arange(len(store)), np.zeros(0, np.int64)
    every = max(2, int(round(1.0 / fraction)))
    val = []
    for drive in np.unique(store.drive_ids):
        idx = np.flatnonzero(store.drive_ids == drive)
        idx = idx[np.argsort(store.keyframe_index[idx], kind="stable")]
        runs = np.arange(len(idx)) // max(1, block)
        if len(idx) == 0 or runs[-1] < 1:
            continue  # a drive of one run keeps all its keyframes for training
        # Offset so the held-out runs sit inside the drive, not always at its start.
        val.extend(idx[(runs % every) == min(every // 2, runs[-1])].tolist())
    val = np.asarray(sorted(val), np.int64)
    train = np.setdiff1d(np.arange(len(store)), val)
    return train, val


def recall_at_1(query_desc: np.ndarray, query_pos: np.ndarray, db_desc: np.ndarray, db_pos: np.ndarray, threshold_m: float) -> float:
    """Share of queries whose nearest database descriptor (L2) lies within ``threshold_m`` of the query."""
    if len(query_desc) == 0:
        return float("nan")
    sims = query_desc @ db_desc.T  # unit vectors: max inner product = min L2
    top = np.argmax(sims, axis=1)
    err = np.linalg.norm(db_pos[top] - query_pos, axis=1)
    return float(np.mean(err <= threshold_m))
