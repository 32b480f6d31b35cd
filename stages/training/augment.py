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


# --- pair augmentation on network inputs (camera and depth tensors) --------------------------------------

_MEAN = np.array([0.485, 0.456, 0.406], np.float32).reshape(1, 3, 1, 1)
_STD = np.array([0.229, 0.224, 0.225], np.float32).reshape(1, 3, 1, 1)


def photometric(rgb, rng: np.random.Generator, strength: float):
    """Random exposure, gamma and white balance per camera image (normalised (B, 3, H, W) tensor).

    Why: a map drive is recorded under one light; the car that localizes later drives under another. With
    ``strength`` 1: gamma in exp(+-0.4), gain in [0.7, 1.3], per-channel gain in [0.9, 1.1].
    """
    import torch

    if strength <= 0:
        return rgb
    b = rgb.shape[0]
    mean, std = torch.from_numpy(_MEAN).to(rgb), torch.from_numpy(_STD).to(rgb)
    u = (rgb * std + mean).clamp(0, 1)
    gamma = torch.from_numpy(np.exp(rng.uniform(-0.4, 0.4, (b, 1, 1, 1)) * strength).astype(np.float32)).to(rgb)
    gain = torch.from_numpy((1 + rng.uniform(-0.3, 0.3, (b, 1, 1, 1)) * strength).astype(np.float32)).to(rgb)
    wb = torch.from_numpy((1 + rng.uniform(-0.1, 0.1, (b, 3, 1, 1)) * strength).astype(np.float32)).to(rgb)
    return ((u ** gamma * gain * wb).clamp(0, 1) - mean) / std


def flip_pairs(rgb, depth, rng: np.random.Generator, prob: float):
    """Mirror (camera image, depth image) pairs left-right together with probability ``prob``.

    A mirrored pair is still a consistent pair (the same mirrored place seen by both sensors), so it is
    a new training place for free.
    """
    import torch

    if prob <= 0:
        return rgb, depth
    f = torch.from_numpy(rng.random(len(rgb)) < prob).to(rgb.device)
    return (torch.where(f.view(-1, 1, 1, 1), rgb.flip(3), rgb), torch.where(f.view(-1, 1, 1, 1), depth.flip(3), depth))


def cast_shadows(rgb, rng: np.random.Generator, prob: float):
    """Darken 1-3 random slanted bands of a camera image with probability ``prob`` (cast shadows).

    Why: the sun moves between the map drive and the drive that localizes, and with it every shadow
    on the road and the facades; global exposure jitter cannot teach that. Each band: a random
    position and slant, 5-50 % of the width, from a random height down to the bottom, 0.35-0.7 x dark.
    Measured (tiny, 5 min, bf16): drive-1 revisit recall@1 0.443 -> 0.546 with prob 0.6.
    """
    import torch

    if prob <= 0:
        return rgb
    b, _c, h, w = rgb.shape
    mean, std = torch.from_numpy(_MEAN).to(rgb), torch.from_numpy(_STD).to(rgb)
    u = rgb * std + mean
    yy = torch.arange(h, dtype=torch.float32, device=rgb.device).view(h, 1)
    xx = torch.arange(w, dtype=torch.float32, device=rgb.device).view(1, w)
    gain = torch.ones(b, 1, h, w, dtype=rgb.dtype, device=rgb.device)
    for i in range(b):
        if rng.random() >= prob:
            continue
        for _ in range(int(rng.integers(1, 4))):
            x0, slant = rng.uniform(-0.5, 1.5) * w, rng.uniform(-4.0, 4.0)
            half = rng.uniform(0.05, 0.5) * w / 2
            band = ((xx - (x0 + slant * (yy - h))).abs() < half) & (yy > rng.uniform(0.0, 0.8) * h)
            gain[i, 0][band] *= float(rng.uniform(0.35, 0.7))
    return ((u * gain).clamp(0, 1) - mean) / std
