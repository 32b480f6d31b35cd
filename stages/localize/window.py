"""The sequence smoother's default window, derived from the query rate and the map's keyframe spacing.

The window (``1 / (1 - gamma)`` query frames of memory, see ``sequence.py``) should cover a stretch of
road, not a number of frames: 20 frames are 10 s of driving at 2 Hz but 2 s at 10 Hz. The derived window
covers ``keyframes`` map keyframe spacings of travel at ``typical_speed_mps``::

    window = round(keyframes * spacing_m / (typical_speed_mps * dt_s))

with ``dt_s`` the median interval between consecutive queries of the drive (the camera's frame period,
times ``--every``; for ``--keyframes`` the travel time between two queries) and ``spacing_m`` the map's
median keyframe spacing. The defaults (20 keyframes, 10 m/s) reproduce the window tuned on the demo
(2 Hz queries, 5 m keyframes, a car at ~10 m/s: 20 frames = 100 m) and give 100 frames at 10 Hz (KITTI):
the same 100 m of road. 10 m/s is a typical city speed; a car twice as fast fills the window in half the
distance's time, which the smoother's motion band (from the stamps, up to ``max_speed_mps``) absorbs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: ``localize.sequence_window`` value that asks for the derived window
DERIVED = -1
MIN_WINDOW = 2  # a window of 1 frame forgets everything at once (gamma = 0)
MAX_WINDOW = 2000  # bounds gamma away from 1 on logs with very dense frames


@dataclass(frozen=True)
class WindowChoice:
    """The window a drive's smoother used, and what it was derived from (None when given explicitly)."""

    frames: int
    query_rate_hz: float | None = None
    spacing_m: float | None = None


def median_interval_s(stamps_ns: np.ndarray) -> float | None:
    """Median positive interval between consecutive query stamps (time order), None with fewer than two."""
    s = np.sort(np.asarray(stamps_ns, np.int64))
    dt = np.diff(s).astype(np.float64) * 1e-9
    dt = dt[dt > 0]
    return float(np.median(dt)) if len(dt) else None


def derived_window(stamps_ns: np.ndarray, spacing_m: float, keyframes: float = 20.0,
                   typical_speed_mps: float = 10.0) -> WindowChoice:
    """The window covering ``keyframes`` keyframe spacings at ``typical_speed_mps`` (see the module doc).

    A drive with fewer than two distinct stamps gets ``keyframes`` frames (nothing to smooth anyway).
    """
    dt = median_interval_s(stamps_ns)
    if dt is None or not spacing_m > 0 or not typical_speed_mps > 0:
        return WindowChoice(frames=int(max(MIN_WINDOW, round(keyframes))), spacing_m=spacing_m)
    frames = int(np.clip(round(keyframes * spacing_m / (typical_speed_mps * dt)), MIN_WINDOW, MAX_WINDOW))
    return WindowChoice(frames=frames, query_rate_hz=1.0 / dt, spacing_m=float(spacing_m))


def sequence_params(localize_cfg, window: int | None = None, mode: str | None = None):
    """SequenceParams from a LocalizeConfig (``window``/``mode`` override its sequence_window/_mode); None for 0.

    Each field ``f`` of SequenceParams that the config has as ``sequence_<f>`` is taken from the config.
    """
    from dataclasses import fields

    from stages.localize.sequence import SequenceParams

    lc = localize_cfg
    window = lc.sequence_window if window is None else window
    if window == 0:
        return None
    values = {f.name: getattr(lc, f"sequence_{f.name}") for f in fields(SequenceParams) if hasattr(lc, f"sequence_{f.name}")}
    return SequenceParams(**{**values, "window": window, "mode": mode or lc.sequence_mode})
