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


def _in_unit_range(rgb, change):
    """``change`` applied to a normalised camera batch in [0, 1] pixel units, clamped and normalised back."""
    import torch

    mean, std = torch.from_numpy(_MEAN).to(rgb), torch.from_numpy(_STD).to(rgb)
    return (change(rgb * std + mean).clamp(0, 1) - mean) / std


def photometric(rgb, rng: np.random.Generator, strength: float):
    """Random exposure, gamma and white balance per camera image (normalised (B, 3, H, W) tensor).

    Why: a map drive is recorded under one light; the car that localizes later drives under another. With
    ``strength`` 1: gamma in exp(+-0.4), gain in [0.7, 1.3], per-channel gain in [0.9, 1.1].
    """
    import torch

    if strength <= 0:
        return rgb
    b = rgb.shape[0]
    gamma = torch.from_numpy(np.exp(rng.uniform(-0.4, 0.4, (b, 1, 1, 1)) * strength).astype(np.float32)).to(rgb)
    gain = torch.from_numpy((1 + rng.uniform(-0.3, 0.3, (b, 1, 1, 1)) * strength).astype(np.float32)).to(rgb)
    wb = torch.from_numpy((1 + rng.uniform(-0.1, 0.1, (b, 3, 1, 1)) * strength).astype(np.float32)).to(rgb)
    return _in_unit_range(rgb, lambda u: u.clamp(0, 1) ** gamma * gain * wb)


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
    sel = np.flatnonzero(rng.random(b) < prob)
    if len(sel) == 0:
        return rgb
    # all bands of the batch at once (a Python loop per band cost ~7 % of a training step)
    counts = rng.integers(1, 4, len(sel))
    nb = int(counts.sum())
    x0, slant = rng.uniform(-0.5, 1.5, nb) * w, rng.uniform(-4.0, 4.0, nb)
    half = rng.uniform(0.05, 0.5, nb) * w / 2
    top, dark = rng.uniform(0.0, 0.8, nb) * h, rng.uniform(0.35, 0.7, nb)
    yy = np.arange(h, dtype=np.float32).reshape(1, h, 1)
    xx = np.arange(w, dtype=np.float32).reshape(1, 1, w)
    col = lambda v: v.astype(np.float32).reshape(-1, 1, 1)
    band = (np.abs(xx - (col(x0) + col(slant) * (yy - h))) < col(half)) & (yy > col(top))
    factor = np.where(band, col(dark), np.float32(1.0))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    gain = np.ones((b, 1, h, w), np.float32)
    gain[sel, 0] = np.multiply.reduceat(factor, starts, axis=0)  # bands of one image multiply
    return _in_unit_range(rgb, lambda u: u * torch.from_numpy(gain).to(rgb))


def relight_facades(rgb, rng: np.random.Generator, prob: float):
    """Scale 2-6 random vertical segments of a camera image by gains in [0.55, 1.45] with probability ``prob``.

    Why: when the sun moves, facades that faced it fall into shade and shaded ones light up; a street
    seen under another sun is mostly that, column by column (buildings stand side by side). Segment
    edges are softened over ~4 % of the width so the network cannot key on the seams. Measured (tiny,
    50 epochs, same seed, with the shadows): drive-1 revisit recall@1 per image 0.382 -> 0.458 with prob 0.6.
    """
    import torch

    if prob <= 0:
        return rgb
    b, _c, _h, w = rgb.shape
    gains = np.ones((b, w), np.float32)
    cols = np.arange(w)
    soft = max(1, int(round(0.04 * w)))
    kernel = np.ones(2 * soft + 1, np.float32) / (2 * soft + 1)
    for i in range(b):
        if rng.random() >= prob:
            continue
        n = int(rng.integers(2, 7))
        cuts = np.sort(rng.uniform(0, w, n - 1))
        seg = np.searchsorted(cuts, cols)
        g = rng.uniform(0.55, 1.45, n).astype(np.float32)[seg]
        gains[i] = np.convolve(np.pad(g, soft, mode="edge"), kernel, mode="valid")
    gain = torch.from_numpy(gains).to(rgb).view(b, 1, 1, w)
    return _in_unit_range(rgb, lambda u: u * gain)
