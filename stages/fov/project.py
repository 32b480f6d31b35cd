"""LiDAR points -> sparse range image in the camera (paper section III-A: [u v]^T = K(R p + t)).

Pixel convention (OpenCV): u is the column, v the row, pixel (r, c) covers [c, c+1) x [r, r+1) in
continuous image coordinates, so a point lands in pixel (floor(v), floor(u)).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.errors import CalibrationError, InputError

# Points this close to (or behind) the camera plane are dropped: their projection is unstable.
MIN_CAM_Z_M = 1e-3


@dataclass
class ProjectedDepth:
    """A projected cloud: ``depth_m`` (H, W) float32 with 0 = empty; ``in_image`` (N,) which points landed."""

    depth_m: np.ndarray
    in_image: np.ndarray


def check_calibration(K: np.ndarray, T_cam_lidar: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Return ``K`` (3, 3, last row [0, 0, 1]) and ``T_cam_lidar`` (4, 4) as float64; CalibrationError if malformed."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[2, 2] == 0:
        raise CalibrationError(f"camera intrinsics K must be a finite 3x3 matrix, got {np.asarray(K).tolist()}")
    K = K / K[2, 2]
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 0] != 0 or K[2, 1] != 0:
        raise CalibrationError(
            f"camera intrinsics K must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
            f"with fx, fy > 0, got {K.tolist()}"
        )
    if T_cam_lidar is not None:
        T_cam_lidar = np.asarray(T_cam_lidar, dtype=np.float64)
        if T_cam_lidar.shape != (4, 4) or not np.all(np.isfinite(T_cam_lidar)):
            raise CalibrationError(
                f"T_cam_lidar must be a finite 4x4 matrix, got shape {T_cam_lidar.shape}; check the extrinsic"
            )
    return K, T_cam_lidar


def _projection(K: np.ndarray, T_cam_lidar: np.ndarray) -> np.ndarray:
    # (3, 4): [u*z, v*z, z] = P [p; 1]; K's last row [0, 0, 1] makes the third row camera z.
    return K @ T_cam_lidar[:3, :]


def _row(P: np.ndarray, k: int, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    # Explicit per-coordinate products on contiguous columns: measured 2x faster than einsum and
    # ~25x faster than (N, 3) @ (3, 3) through BLAS on this machine.
    return P[k, 0] * x + P[k, 1] * y + P[k, 2] * z + P[k, 3]


def _columns64(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # x, y, z as contiguous float64 columns: converting one column at a time measured ~7x faster than
    # (N, 3).astype(float64).T.copy(); the values are the same.
    return tuple(np.ascontiguousarray(points[:, i], dtype=np.float64) for i in range(3))


def pixel_coords(points_lidar: np.ndarray, K: np.ndarray, T_cam_lidar: np.ndarray):
    """Continuous ``(u, v, z_cam)`` of each point (float64, no filtering), ``K`` as from check_calibration."""
    P = _projection(K, T_cam_lidar)
    x, y, z = _columns64(np.asarray(points_lidar))
    w = _row(P, 2, x, y, z)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _row(P, 0, x, y, z) / w, _row(P, 1, x, y, z) / w, w


def project_lidar(
    points_lidar: np.ndarray,
    K: np.ndarray,
    T_cam_lidar: np.ndarray,
    width: int,
    height: int,
    *,
    max_range_m: float | None = None,
    min_row: int = 0,
) -> ProjectedDepth:
    """Project LiDAR points into a ``height`` x ``width`` image; pixel = range ||p|| in the LiDAR frame.

    The nearest point wins a pixel (z-buffer). Points with camera z <= 1 mm (behind the camera) and
    points outside the image are dropped (``in_image`` False). Non-finite points are dropped too.
    Optionally also points farther than ``max_range_m`` and points landing above row ``min_row``
    (rows a crop will cut), so ``in_image`` is exactly the points kept.
    """
    K, T_cam_lidar = check_calibration(K, T_cam_lidar)
    p = np.asarray(points_lidar)
    if p.ndim != 2 or p.shape[1] < 3:
        raise InputError(f"point cloud must be (N, 3), got shape {p.shape}")
    P = _projection(K, T_cam_lidar)
    x, y, z = _columns64(p)
    with np.errstate(invalid="ignore"):
        front = np.flatnonzero(_row(P, 2, x, y, z) > MIN_CAM_Z_M)  # a spinning LiDAR: half is behind
    x, y, z = x[front], y[front], z[front]
    w = _row(P, 2, x, y, z)
    u = _row(P, 0, x, y, z) / w
    v = _row(P, 1, x, y, z) / w
    rng = np.sqrt(x * x + y * y + z * z)
    inside = (u >= 0) & (u < width) & (v >= max(0, int(min_row))) & (v < height)  # NaN compares False
    if max_range_m is not None:
        inside &= rng <= max_range_m
    hit = front[inside]
    in_image = np.zeros(len(p), dtype=bool)
    in_image[hit] = True
    flat = np.full(height * width, np.inf, dtype=np.float32)
    if len(hit):
        pix = v[inside].astype(np.int64) * width + u[inside].astype(np.int64)  # truncation = floor, u, v >= 0
        rng = rng[inside].astype(np.float32)
        # z-buffer: the nearest range wins a pixel. np.minimum.at measured 0.6 ms for 120k points vs
        # 11 ms for sort-then-assign (and fancy assignment with repeated indices has no defined order).
        np.minimum.at(flat, pix, rng)
    np.putmask(flat, np.isinf(flat), np.float32(0.0))  # pixels no point reached: empty (3x faster than flat[mask] = 0)
    return ProjectedDepth(depth_m=flat.reshape(height, width), in_image=in_image)
