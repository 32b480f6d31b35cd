"""KITTI raw calibration read the way the KITTI devkit states it, for tests that check modalink against
references of their own: nothing here calls the product's readers or projection."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """``key: v1 v2 ...`` lines of a KITTI calibration file as float arrays (``calib_time`` is skipped)."""
    out = {}
    for line in Path(path).read_text().splitlines():
        key, _, value = line.partition(":")
        try:
            out[key.strip()] = np.array([float(x) for x in value.split()])
        except ValueError:
            pass  # calib_time
    return out


def kitti_cam2(date_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """K of the rectified camera 2 and T_cam2_velo = [I | K^-1 P[:, 3]] R_rect_00 T_cam0_velo."""
    c2c = read_calib(Path(date_dir) / "calib_cam_to_cam.txt")
    v2c = read_calib(Path(date_dir) / "calib_velo_to_cam.txt")
    P = c2c["P_rect_02"].reshape(3, 4)
    K = P[:, :3]
    T_velo = np.eye(4)
    T_velo[:3, :3], T_velo[:3, 3] = v2c["R"].reshape(3, 3), v2c["T"]
    R_rect = np.eye(4)
    R_rect[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    T_off = np.eye(4)
    T_off[:3, 3] = np.linalg.solve(K, P[:, 3])
    return K, T_off @ R_rect @ T_velo


def top_by_sweep(K: np.ndarray, width: int, T: np.ndarray, elev_deg: float) -> int:
    """ceil of the lowest image row reached by the +elev_deg cone of LiDAR directions (rotation only)."""
    az = np.deg2rad(np.linspace(-89, 89, 200_001))
    e = math.radians(elev_deg)
    c = T[:3, :3] @ np.stack([math.cos(e) * np.cos(az), math.cos(e) * np.sin(az), np.full_like(az, math.sin(e))])
    f = c[2] > 0
    u = K[0, 0] * c[0, f] / c[2, f] + K[0, 2]
    v = K[1, 1] * c[1, f] / c[2, f] + K[1, 2]
    return math.ceil(v[(u >= 0) & (u <= width)].max())
