"""Camera/LiDAR pairing by nearest stamp within a tolerance (vectorised, searchsorted)."""
from __future__ import annotations

import numpy as np

from schemas.errors import InputError


def _nearest(sorted_ns: np.ndarray, query_ns: np.ndarray) -> np.ndarray:
    """Index into ``sorted_ns`` of the nearest stamp to each query (the earlier one on a tie)."""
    if len(sorted_ns) == 1:
        return np.zeros(len(query_ns), dtype=np.int64)
    hi = np.clip(np.searchsorted(sorted_ns, query_ns, side="left"), 1, len(sorted_ns) - 1)
    lo = hi - 1
    take_hi = np.abs(sorted_ns[hi] - query_ns) < np.abs(query_ns - sorted_ns[lo])
    return np.where(take_hi, hi, lo).astype(np.int64)


def _check_sorted(ns: np.ndarray, what: str) -> np.ndarray:
    ns = np.asarray(ns, dtype=np.int64).reshape(-1)
    if np.any(np.diff(ns) < 0):
        bad = int(np.flatnonzero(np.diff(ns) < 0)[0]) + 1
        raise InputError(f"{what} stamps go backwards at message {bad} ({int(ns[bad - 1])} -> {int(ns[bad])} ns)")
    return ns


def pair_nearest(cam_ns: np.ndarray, lidar_ns: np.ndarray, tolerance_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Pair camera frames with LiDAR scans by mutually nearest stamp within ``tolerance_ns``.

    A camera frame pairs with its nearest scan, and only if that scan's nearest camera frame is this
    one (mutual nearest). So a scan serves one camera frame at most: with a camera faster than the
    LiDAR (e.g. 30 Hz vs 10 Hz) the extra frames would otherwise reuse one scan for depth images of
    several slightly different instants; keeping only the best-synchronised frame gives every pair
    the smallest time offset, and at 5 m keyframe spacing no keyframe is lost. Ties go to the earlier
    stamp. Inputs must be sorted (non-decreasing).

    Returns:
        ``(cam_idx, lidar_idx)``: int64 arrays of equal length, ``cam_idx`` increasing; unpaired frames
        are the camera indices not in ``cam_idx`` (the caller counts them as skipped).
    """
    cam = _check_sorted(cam_ns, "camera")
    lidar = _check_sorted(lidar_ns, "LiDAR")
    if len(cam) == 0 or len(lidar) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    lidar_of_cam = _nearest(lidar, cam)
    cam_of_lidar = _nearest(cam, lidar)
    cam_idx = np.arange(len(cam), dtype=np.int64)
    mutual = cam_of_lidar[lidar_of_cam] == cam_idx
    close = np.abs(lidar[lidar_of_cam] - cam) <= int(tolerance_ns)
    keep = mutual & close
    return cam_idx[keep], lidar_of_cam[keep]
