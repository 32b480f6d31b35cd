"""Virtual views: the real camera yawed about the vehicle's up axis, and the bounded scan they are rendered from.

A virtual view keeps the real camera's position, intrinsics, crop and resolution and turns it by
``yaw_deg`` about the vehicle's up axis (positive = counter-clockwise seen from above = turned left).
The up axis is the LiDAR's z axis: a spinning LiDAR is mounted level, turning about the vertical, so
its z axis is the vehicle's up in every log the readers accept (x forward, y left, z up; REP 103, KITTI).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.config import FovConfig
from schemas.errors import InputError


def T_camview_cam(T_cam_lidar: np.ndarray, yaw_deg: float) -> np.ndarray:
    """4x4 mapping points in the real camera's frame into the frame of the camera yawed by ``yaw_deg``.

    Pure rotation (same optical centre). The view's pose in the world is
    ``T_world_cam @ inv(T_camview_cam)``. Yaw 0 gives the identity exactly.
    """
    T = np.eye(4)
    if float(yaw_deg) % 360.0 == 0.0:
        return T
    up_cam = np.asarray(T_cam_lidar, dtype=np.float64)[:3, 2]  # LiDAR z axis seen from the camera
    up_cam = up_cam / np.linalg.norm(up_cam)
    R_cam_view = Rotation.from_rotvec(np.radians(float(yaw_deg)) * up_cam).as_matrix()  # view axes in the camera frame
    T[:3, :3] = R_cam_view.T
    return T


def T_world_view(T_world_cam: np.ndarray, T_cam_lidar: np.ndarray, yaw_deg: float) -> np.ndarray:
    """The yawed view's camera pose in the world (4x4): ``T_world_cam @ inv(T_camview_cam)``."""
    R = T_camview_cam(T_cam_lidar, yaw_deg)
    inv = np.eye(4)
    inv[:3, :3] = R[:3, :3].T  # a rotation's inverse is its transpose
    return np.asarray(T_world_cam, dtype=np.float64) @ inv


def ego_points(points_lidar: np.ndarray, ego_box_m: tuple[float, ...]) -> np.ndarray:
    """(N,) bool: points inside the ego vehicle's box (LiDAR frame, x_min, x_max, y_min, y_max, z_min, z_max)."""
    x0, x1, y0, y1, z0, z1 = (float(v) for v in ego_box_m)
    p = np.asarray(points_lidar)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z >= z0) & (z <= z1)


def bounded_scan(points_lidar: np.ndarray, cfg: FovConfig) -> np.ndarray:
    """The scan every view is rendered from: finite points within ``max_depth_m``, the ego vehicle removed.

    Returns (M, 3) float32 in the LiDAR frame, in the scan's own order. What it drops no view could
    show (beyond range) or should show (the car itself), so rendering from it changes no other pixel.
    """
    p = np.asarray(points_lidar)
    if p.ndim != 2 or p.shape[1] < 3:
        raise InputError(f"point cloud must be (N, 3), got shape {p.shape}")
    p = p[:, :3]
    keep = within_range(p, cfg.max_depth_m)
    keep &= ~ego_points(p, cfg.ego_box_m)
    # np.compress: the same rows as boolean indexing, several times faster on (N, 3) rows.
    return np.ascontiguousarray(np.compress(keep, p, axis=0), dtype=np.float32)


def within_range(points_lidar: np.ndarray, max_range_m: float) -> np.ndarray:
    """(N,) bool: finite points whose range ``sqrt(x^2 + y^2 + z^2)`` (float64) is at most ``max_range_m``.

    One float64 column at a time, summed as ``(x*x + y*y) + z*z``. A NaN or infinite coordinate makes the
    range NaN or infinite, so a finite bound rejects it without a separate finiteness pass.
    """
    p = np.asarray(points_lidar)
    x, y, z = (np.asarray(p[:, i], dtype=np.float64) for i in range(3))
    with np.errstate(invalid="ignore"):
        r2 = x * x
        r2 += y * y
        r2 += z * z
        keep = np.sqrt(r2) <= max_range_m
    if not np.isfinite(max_range_m):
        keep &= np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    return keep
