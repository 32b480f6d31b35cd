"""Keyframe rule: the first frame, then each frame >= spacing_m travelled since the LAST keyframe."""
from __future__ import annotations

import numpy as np

from schemas.errors import ConfigError, InputError

# Cumulative float sums (0.1 + 0.1 + ...) land a hair below exact multiples; 1 nm keeps a frame that
# is "exactly" spacing_m away a keyframe.
_EPS_M = 1e-9


def _check(travelled_m: np.ndarray) -> np.ndarray:
    d = np.asarray(travelled_m, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(d)):
        raise InputError(f"travelled distance is not finite at frame {int(np.flatnonzero(~np.isfinite(d))[0])}")
    if np.any(np.diff(d) < 0):
        raise InputError(
            f"travelled distance decreases at frame {int(np.flatnonzero(np.diff(d) < 0)[0]) + 1}; "
            "it must be cumulative (see stages.poses.trajectory.travelled_m)"
        )
    return d


def select_keyframes(travelled_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices of keyframes: frame 0, then each first frame >= ``spacing_m`` past the previous keyframe.

    Distances are measured from the last keyframe (not multiples of spacing from the start), so a
    frame gap never shifts the following keyframes. One ``searchsorted`` per keyframe, not per frame.
    """
    if not spacing_m > 0:
        raise ConfigError(f"keyframes.spacing_m must be > 0, got {spacing_m!r}")
    d = _check(travelled_m)
    if len(d) == 0:
        return np.zeros(0, dtype=np.int64)
    out = [0]
    k = 0
    while True:
        k = int(np.searchsorted(d, d[k] + spacing_m - _EPS_M, side="left"))
        if k >= len(d):
            break
        out.append(k)
    return np.asarray(out, dtype=np.int64)


def drive_length_m(travelled_m: np.ndarray) -> float:
    """Path length of the drive (m): last minus first travelled distance, 0 for fewer than 2 frames."""
    d = _check(travelled_m)
    return float(d[-1] - d[0]) if len(d) >= 2 else 0.0
