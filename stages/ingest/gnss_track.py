"""The drive's GNSS track paired with its poses, for the shard-set manifest (what build-map georeferences with).

Each entry is a fix (WGS84) and the pose source's body position at the fix's stamp, in the drive's world
frame. Fixes are thinned to one per ``step_m`` of travel so a long drive keeps a small manifest.
"""
from __future__ import annotations

from typing import Any

import numpy as np

TRACK_VERSION = 1


def gnss_track(index, step_m: float = 5.0) -> dict[str, Any] | None:
    """``{"source", "lat_deg", "lon_deg", "alt_m", "sigma_m", "x", "y", "z", ...}`` or None without GNSS or poses."""
    from stages.poses.trajectory import Trajectory

    fixes = getattr(index, "gnss", None)
    if fixes is None or len(fixes) == 0 or index.poses is None or len(index.poses.stamps_ns) < 2:
        return None
    traj = Trajectory(index.poses.stamps_ns, index.poses.T_world_body, source=index.poses.source)
    covered = traj.covers(fixes.stamps_ns)
    if not covered.any():
        return None
    xyz = traj.interpolate(fixes.stamps_ns[covered])[:, :3, 3]
    keep = _thin(xyz, step_m)
    sel = np.flatnonzero(covered)[keep]
    sigma = fixes.sigma_m[sel]
    return {
        "version": TRACK_VERSION, "source": fixes.source, "world_frame": index.poses.world_frame,
        "fixes_total": len(fixes), "dropped": dict(fixes.dropped),
        "lat_deg": [round(float(v), 9) for v in fixes.lat_deg[sel]],
        "lon_deg": [round(float(v), 9) for v in fixes.lon_deg[sel]],
        "alt_m": [round(float(v), 3) for v in fixes.alt_m[sel]],
        "sigma_m": [round(float(v), 3) if np.isfinite(v) else None for v in sigma],
        "x": [round(float(v), 3) for v in xyz[keep, 0]], "y": [round(float(v), 3) for v in xyz[keep, 1]],
        "z": [round(float(v), 3) for v in xyz[keep, 2]],
    }


def _thin(xyz: np.ndarray, step_m: float) -> np.ndarray:
    """Indices of positions at least ``step_m`` of travel apart (the first always kept)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
    bins = np.floor(s / max(step_m, 1e-6)).astype(np.int64)
    return np.flatnonzero(np.concatenate([[True], np.diff(bins) > 0]))


def track_arrays(track: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(lat, lon, alt, xyz (N, 3)) of a manifest's track (malformed entries give empty arrays)."""
    try:
        lat, lon, alt = (np.asarray(track[k], np.float64) for k in ("lat_deg", "lon_deg", "alt_m"))
        xyz = np.stack([np.asarray(track[k], np.float64) for k in ("x", "y", "z")], axis=1)
        if not (len(lat) == len(lon) == len(alt) == len(xyz)):
            raise ValueError
        return lat, lon, alt, xyz
    except (KeyError, TypeError, ValueError):
        e = np.zeros(0)
        return e, e, e, np.zeros((0, 3))
