"""Training augmentation (paper section IV): perturb the LiDAR cloud, then re-project it into a depth image.

The cloud stored with each keyframe (LiDAR frame, the points in the cropped camera frustum) is rotated by a
random yaw in ``[-rotation_deg, rotation_deg]`` about the LiDAR z axis and shifted by a random vector in
``[-shift_m, shift_m]^3``, then projected with ``T_cam_lidar`` and the cropped intrinsics (scaled to the
model input) and completed along columns (paper eq. 2) by the FoV stage's ``reproject_depth`` — the same
projection and completion ingest used to build the stored depth image.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.config import FovConfig
from stages.fov.transform import reproject_depth


def random_rigid(rng: np.random.Generator, rotation_deg: float, shift_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A random (R, t): yaw about z uniform in +-rotation_deg, t uniform in +-shift_m per axis."""
    yaw = rng.uniform(-rotation_deg, rotation_deg)
    t = rng.uniform(-shift_m, shift_m, size=3)
    return Rotation.from_euler("z", yaw, degrees=True).as_matrix(), t


def augmented_depth(cloud_xyz: np.ndarray, T_cam_lidar: np.ndarray, K: np.ndarray, width: int, height: int,
                    rng: np.random.Generator, rotation_deg: float, shift_m: float, fov: FovConfig,
                    scale: float = 1.0) -> np.ndarray | None:
    """A perturbed, re-projected and completed (height, width) depth image; None when there is no cloud.

    ``scale`` = model input width / shard width: the completion search range is scaled with it.
    """
    if len(cloud_xyz) == 0:
        return None
    R, t = random_rigid(rng, rotation_deg, shift_m)
    cfg = replace(fov, completion_search_px=max(1, int(round(fov.completion_search_px * scale))))
    depth, _ = reproject_depth(cloud_xyz, K, T_cam_lidar, width, height, cfg, R_aug=R, t_aug=t)
    return depth.astype(np.float32)
