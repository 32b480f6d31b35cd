"""Timing of the FoV hot paths: depth completion per crop, projection of a full scan, the whole transform.

Returns figures; printing is the CLI's job (``modalink bench``). Inputs are synthetic and seeded.
"""
from __future__ import annotations

import time

import numpy as np

from schemas.config import FovConfig
from stages.fov.complete import complete_depth
from stages.fov.crop import R_CAM_LIDAR_LEVEL
from stages.fov.project import project_lidar
from stages.fov.transform import fov_transform

# KITTI raw camera 2 (rectified) intrinsics and image size: the paper's setting.
K_KITTI = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
KITTI_W, KITTI_H = 1242, 375


def synthetic_scan(n_beams: int = 64, n_azimuth: int = 1875, seed: int = 0) -> np.ndarray:
    """A 360 deg spinning-LiDAR-like cloud (HDL-64 elevations +2 to -24.8 deg), ranges 3-60 m, float32 (N, 3)."""
    rng = np.random.default_rng(seed)
    elev = np.deg2rad(np.linspace(2.0, -24.8, n_beams))[:, None]
    az = np.linspace(-np.pi, np.pi, n_azimuth, endpoint=False)[None, :]
    r = rng.uniform(3.0, 60.0, (n_beams, n_azimuth))
    xyz = np.stack([r * np.cos(elev) * np.cos(az), r * np.cos(elev) * np.sin(az), r * np.sin(elev) * np.ones_like(az)], -1)
    return xyz.reshape(-1, 3).astype(np.float32)


def _median_ms(fn, repeats: int) -> tuple[float, float, float]:
    fn()  # warm-up (caches, allocator)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    ms = np.asarray(times) * 1e3
    # The minimum is the figure least disturbed by other processes on a shared machine.
    return float(np.median(ms)), float(np.percentile(ms, 90)), float(ms.min())


def time_completion(
    width: int = 800, height: int = 128, repeats: int = 50, density: float = 0.165, seed: int = 0
) -> dict:
    """Median / p90 / min ms of eq. 2 completion on a ``height`` x ``width`` sparse crop (``density`` = measured
    share; 0.165 is what KITTI drive 0013 frame 0 gives at 800x128), of projecting a 120k-point scan into
    a KITTI-size image, and of the whole FoV transform of that scan.
    """
    cfg = FovConfig(out_width=width, out_height=height)
    rng = np.random.default_rng(seed)
    sparse = np.where(rng.random((height, width)) < density, rng.uniform(1.0, 80.0, (height, width)), 0.0)
    sparse = sparse.astype(np.float32)
    comp_med, comp_p90, comp_min = _median_ms(
        lambda: complete_depth(sparse, cfg.completion_search_px, cfg.completion_sigma_m), repeats
    )
    cloud = synthetic_scan(seed=seed)
    T_cam_lidar = np.eye(4)
    T_cam_lidar[:3, :3] = R_CAM_LIDAR_LEVEL
    proj_med, proj_p90, proj_min = _median_ms(lambda: project_lidar(cloud, K_KITTI, T_cam_lidar, KITTI_W, KITTI_H), repeats)
    rgb = rng.integers(0, 256, (KITTI_H, KITTI_W, 3), dtype=np.uint8)
    fov_med, fov_p90, fov_min = _median_ms(lambda: fov_transform(rgb, cloud, K_KITTI, T_cam_lidar, cfg), max(5, repeats // 5))
    _, mask = complete_depth(sparse, cfg.completion_search_px, cfg.completion_sigma_m)
    return {
        "completion_size": f"{width}x{height}",
        "completion_density": float((sparse > 0).mean()),
        "completion_valid_after": float((mask > 0).mean()),
        "completion_ms_median": comp_med,
        "completion_ms_p90": comp_p90,
        "completion_ms_min": comp_min,
        "projection_points": int(len(cloud)),
        "projection_size": f"{KITTI_W}x{KITTI_H}",
        "projection_ms_median": proj_med,
        "projection_ms_p90": proj_p90,
        "projection_ms_min": proj_min,
        "fov_transform_ms_median": fov_med,
        "fov_transform_ms_p90": fov_p90,
        "fov_transform_ms_min": fov_min,
        "repeats": int(repeats),
    }
