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


def pixel_coords(points_lidar: np.ndarray, K: np.ndarray, T_cam_lidar: np.ndarray):
    """Continuous ``(u, v, z_cam)`` of each point (float64, no filtering), ``K`` as from check_calibration."""
    P = K @ T_cam_lidar[:3, :]  # (3, 4): [u*z, v*z, z] = P [p; 1]; K's last row [0, 0, 1] makes w = z_cam
    # einsum, not `@`: (N, 3) @ (3, 3) through BLAS measured ~25x slower on this machine.
    uvw = np.einsum("ij,kj->ik", np.asarray(points_lidar, dtype=np.float64), P[:, :3]) + P[:, 3]
    z = uvw[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = uvw[:, 0] / z
        v = uvw[:, 1] / z
    return u, v, z


def project_lidar(
    points_lidar: np.ndarray, K: np.ndarray, T_cam_lidar: np.ndarray, width: int, height: int
) -> ProjectedDepth:
    """Project LiDAR points into a ``height`` x ``width`` image; pixel = range ||p|| in the LiDAR frame.

    The nearest point wins a pixel (z-buffer). Points with camera z <= 1 mm (behind the camera) and
    points outside the image are dropped (``in_image`` False). Non-finite points are dropped too.
    """
    K, T_cam_lidar = check_calibration(K, T_cam_lidar)
    p = np.asarray(points_lidar)
    if p.ndim != 2 or p.shape[1] < 3:
        raise InputError(f"point cloud must be (N, 3), got shape {p.shape}")
    p = p[:, :3]
    u, v, z = pixel_coords(p, K, T_cam_lidar)
    with np.errstate(invalid="ignore"):
        ok = (z > MIN_CAM_Z_M) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    flat = np.full(height * width, np.inf, dtype=np.float32)
    if np.any(ok):
        pix = v[ok].astype(np.int64) * width + u[ok].astype(np.int64)  # truncation = floor, u, v >= 0
        rng = np.linalg.norm(p[ok].astype(np.float64), axis=1).astype(np.float32)
        # z-buffer: the nearest range wins a pixel. np.minimum.at measured 0.6 ms for 120k points vs
        # 11 ms for sort-then-assign (and fancy assignment with repeated indices has no defined order).
        np.minimum.at(flat, pix, rng)
    flat[np.isinf(flat)] = 0.0
    depth = flat.reshape(height, width)
    return ProjectedDepth(depth_m=depth, in_image=ok)
