"""Positive pairs from virtual views: a camera image is a positive of a nearby keyframe's view at any yaw.

A map holds every keyframe at several headings (``map.view_yaws_deg``), so training may pair a camera
image with the depth image of another drive's keyframe *turned* to look the way the camera looks: a
drive in the other direction then learns from the mapped drive's 180 deg view. A pair is a positive when
the keyframe lies within ``positive_radius_m`` and the view's heading (its optical axis in the world)
is within ``positive_max_angle_deg`` of the camera's (no angle limit when that is 0).

Codes: a positive is ``keyframe * n_views + view``, ``view`` indexing :func:`training_yaws` (0 = real).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from stages.fov.views import T_world_view


def training_yaws(map_yaws_deg: tuple[float, ...]) -> tuple[float, ...]:
    """The real view (0) first, then the map's other headings (each once, mod 360)."""
    out = [0.0]
    for y in map_yaws_deg:
        if float(y) % 360.0 not in [v % 360.0 for v in out]:
            out.append(float(y))
    return tuple(out)


def view_axes(T_world_cam: np.ndarray, T_cam_lidar: np.ndarray, yaws_deg: tuple[float, ...]) -> np.ndarray:
    """(N, V, 3) optical axes in the world of each keyframe's view at each yaw."""
    return np.stack([np.stack([T_world_view(Tw, Tc, y)[:3, 2] for y in yaws_deg]) for Tw, Tc in zip(T_world_cam, T_cam_lidar)])


def view_positive_codes(positions_m: np.ndarray, axes: np.ndarray, radius_m: float, max_angle_deg: float) -> list[np.ndarray]:
    """For each keyframe i (its real camera as the query): codes ``j * V + v`` of the views that are its positives.

    Args:
        positions_m: (N, 3) camera centres (a view shares its keyframe's centre).
        axes: (N, V, 3) unit optical axes (:func:`view_axes`); ``axes[:, 0]`` the real cameras'.
    """
    n_views = axes.shape[1]
    near = cKDTree(positions_m).query_ball_point(positions_m, radius_m)
    cos_min = math.cos(math.radians(max_angle_deg)) if max_angle_deg > 0 else -2.0
    out = []
    for i, js in enumerate(near):
        js = np.asarray(sorted(js), np.int64)
        ok = axes[js] @ axes[i, 0] >= cos_min  # (len(js), V)
        jj, vv = np.nonzero(ok)
        out.append(js[jj] * n_views + vv)
    return out
