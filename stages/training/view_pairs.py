"""Positive pairs from virtual views: a camera image is a positive of a nearby keyframe's view at any yaw.

A map holds every keyframe at several headings (``map.view_yaws_deg``), so training may pair a camera
image with the depth image of another drive's keyframe *turned* to look the way the camera looks: a
drive in the other direction then learns from the mapped drive's 180 deg view. A pair is a positive when
the view's heading (its optical axis in the world) is within ``positive_max_angle_deg`` of the camera's
(no angle limit when that is 0) and the keyframe lies within ``positive_radius_m`` (real views) or
``view_positive_radius_m`` (turned views). The turned views need the wider radius: a car driving the
other way keeps to the other lane, a lane width (3-4 m) beside the mapped camera, so with the real
views' 3 m almost no keyframe of the other direction is near enough to pair with.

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


def view_positive_codes(positions_m: np.ndarray, axes: np.ndarray, radius_m: float, max_angle_deg: float,
                        view_radius_m: float | None = None) -> list[np.ndarray]:
    """For each keyframe i (its real camera as the query): codes ``j * V + v`` of the views that are its positives.

    Args:
        positions_m: (N, 3) camera centres (a view shares its keyframe's centre).
        axes: (N, V, 3) unit optical axes (:func:`view_axes`); ``axes[:, 0]`` the real cameras'.
        radius_m: how near a keyframe's real view (v = 0) must be.
        view_radius_m: how near a keyframe's turned views (v > 0) must be (None: ``radius_m``).
    """
    n_views = axes.shape[1]
    view_radius_m = radius_m if view_radius_m is None else float(view_radius_m)
    tree = cKDTree(positions_m)
    near = tree.query_ball_point(positions_m, max(radius_m, view_radius_m))
    cos_min = math.cos(math.radians(max_angle_deg)) if max_angle_deg > 0 else -2.0
    out = []
    for i, js in enumerate(near):
        js = np.asarray(sorted(js), np.int64)
        dist = np.linalg.norm(positions_m[js] - positions_m[i], axis=1)
        limit = np.where(np.arange(n_views) == 0, radius_m, view_radius_m)  # (V,)
        ok = (axes[js] @ axes[i, 0] >= cos_min) & (dist[:, None] <= limit[None])  # (len(js), V)
        jj, vv = np.nonzero(ok)
        out.append(js[jj] * n_views + vv)
    return out
