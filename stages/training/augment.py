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
from stages.encoder.preprocess import IMAGENET_MEAN, IMAGENET_STD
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

_MEAN = IMAGENET_MEAN.reshape(1, 3, 1, 1)
_STD = IMAGENET_STD.reshape(1, 3, 1, 1)


def _in_unit_range(rgb, change):
    """``change`` applied to a normalised camera batch in [0, 1] pixel units, clamped and normalised back."""
    import torch

    mean, std = torch.from_numpy(_MEAN).to(rgb), torch.from_numpy(_STD).to(rgb)
    return (change(rgb * std + mean).clamp(0, 1) - mean) / std


def _photometric_draw(rng: np.random.Generator, b: int, strength: float) -> tuple[np.ndarray, ...]:
    """(gamma (b, 1), gain (b, 1), white balance (b, 3)) of ``photometric``."""
    gamma = np.exp(rng.uniform(-0.4, 0.4, (b, 1)) * strength).astype(np.float32)
    gain = (1 + rng.uniform(-0.3, 0.3, (b, 1)) * strength).astype(np.float32)
    wb = (1 + rng.uniform(-0.1, 0.1, (b, 3)) * strength).astype(np.float32)
    return gamma, gain, wb


def flip_mask(rng: np.random.Generator, b: int, prob: float) -> np.ndarray:
    """(b,) bool: which of b (camera, depth) pairs to mirror, each with probability ``prob``."""
    if prob <= 0:
        return np.zeros(b, bool)
    return rng.random(b) < prob


def _shadow_gain(rng: np.random.Generator, b: int, h: int, w: int, prob: float) -> np.ndarray | None:
    """(b, 1, h, w) gains of the cast shadows (1 outside the bands); None when no image is shadowed."""
    if prob <= 0:
        return None
    sel = np.flatnonzero(rng.random(b) < prob)
    if len(sel) == 0:
        return None
    counts = rng.integers(1, 4, len(sel))
    nb = int(counts.sum())
    x0, slant = rng.uniform(-0.5, 1.5, nb) * w, rng.uniform(-4.0, 4.0, nb)
    half = rng.uniform(0.05, 0.5, nb) * w / 2
    top, dark = rng.uniform(0.0, 0.8, nb) * h, rng.uniform(0.35, 0.7, nb)
    # Each band covers, in row y > top, the columns x with |x - centre(y)| < half. Bands of one image
    # multiply, so their log-gains add: mark each row's interval in a difference array (+log at its
    # first column, -log past its last), sum along the row, exponentiate. (A dense (bands, h, w) mask
    # per band cost ~6 % of a training step.)
    image = np.repeat(sel, counts)
    yy = np.arange(h, dtype=np.float64)
    centre = x0[:, None] + slant[:, None] * (yy[None, :] - h)  # (nb, h)
    first = np.clip(np.floor(centre - half[:, None]) + 1, 0, w).astype(np.intp)
    stop = np.clip(np.ceil(centre + half[:, None]), 0, w).astype(np.intp)
    live = (yy[None, :] > top[:, None]) & (stop > first)
    bi, yi = np.nonzero(live)
    log_dark = np.log(dark)[bi]
    row = (image[bi] * h + yi) * (w + 1)
    flat = np.concatenate([row + first[bi, yi], row + stop[bi, yi]])
    diff = np.bincount(flat, np.concatenate([log_dark, -log_dark]), minlength=b * h * (w + 1))
    diff = diff.astype(np.float32).reshape(b, h, w + 1)[:, :, :w]
    return np.exp(np.cumsum(diff, axis=2))[:, None]


def _relight_gain(rng: np.random.Generator, b: int, w: int, prob: float) -> np.ndarray | None:
    """(b, w) per-column gains of the relit facades; None when ``prob`` is 0."""
    if prob <= 0:
        return None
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
    return gains


def augmented_camera_input(rgb_u8: np.ndarray, rng: np.random.Generator, photometric_strength: float,
                           shadow_prob: float, relight_prob: float):
    """(B, H, W, 3) uint8 camera images -> normalised (B, 3, H, W) float tensor, augmented in one pass:

    - photometric (``photometric_strength``): exposure, gamma and white balance per image (gamma in
      exp(+-0.4), gain in [0.7, 1.3], per-channel gain in [0.9, 1.1] at strength 1). A map drive is
      recorded under one light; the car that localizes later drives under another.
    - cast shadows (``shadow_prob``): 1-3 random slanted bands per image, 5-50 % of the width, from a
      random height down, 0.35-0.7 x dark. The sun moves between drives, and every shadow with it;
      global exposure jitter cannot teach that (tiny, 5 min, bf16: drive-1 recall@1 0.443 -> 0.546 at 0.6).
    - relit facades (``relight_prob``): 2-6 vertical segments scaled by 0.55-1.45, edges softened over
      ~4 % of the width. Facades in sun on one drive are in shade on another, column by column (50 epochs,
      same seed: drive-1 recall@1 per image 0.382 -> 0.458 at 0.6).

    Exposure, gamma and white balance become a 256-entry lookup table per image and channel (the input is
    8-bit), the shadow and relight gains one gain map, and [0, 1] pixels are normalised once. The tests
    hold the step-by-step definitions (tests/training/augment_reference.py) that this must equal, draw for
    draw. Measured with the depth input and mirroring (tiny preset, 32 pairs, 2 threads): 25-28 ms ->
    12.6 ms per training step of ~100 ms.
    """
    import torch

    b, h, w, _c = rgb_u8.shape
    levels = np.arange(256, dtype=np.float32) / 255.0
    if photometric_strength > 0:
        gamma, gain, wb = _photometric_draw(rng, b, photometric_strength)
        lut = np.clip(levels[None, None, :] ** gamma[:, :, None] * gain[:, :, None] * wb[:, :, None], 0.0, 1.0)
    else:
        lut = np.broadcast_to(levels, (b, 3, 256))
    shadow = _shadow_gain(rng, b, h, w, shadow_prob)
    relight = _relight_gain(rng, b, w, relight_prob)
    mean, std = _MEAN.reshape(1, 3, 1), _STD.reshape(1, 3, 1)
    if shadow is None and relight is None:
        lut = (lut - mean) / std  # normalised straight from the table
    lut = torch.from_numpy(np.ascontiguousarray(lut, dtype=np.float32))
    idx = torch.from_numpy(np.ascontiguousarray(rgb_u8.transpose(0, 3, 1, 2))).reshape(b, 3, h * w).long()
    x = torch.gather(lut, 2, idx).view(b, 3, h, w)
    if shadow is None and relight is None:
        return x
    g = torch.from_numpy(shadow) if shadow is not None else torch.ones((b, 1, h, w))
    if relight is not None:
        g = g * torch.from_numpy(relight).view(b, 1, 1, w)
    x.mul_(g).clamp_(0.0, 1.0)
    return x.sub_(torch.from_numpy(_MEAN)).div_(torch.from_numpy(_STD))
