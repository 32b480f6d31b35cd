"""Reference augmentations, one step at a time on normalised (B, 3, H, W) tensors: the definitions that
``stages.training.augment.augmented_camera_input`` (the one path training runs) must reproduce in one pass."""
from __future__ import annotations

import numpy as np

from stages.training.augment import _in_unit_range, _photometric_draw, _relight_gain, _shadow_gain, flip_mask


def photometric(rgb, rng: np.random.Generator, strength: float):
    """Random exposure, gamma and white balance per camera image (normalised (B, 3, H, W) tensor).

    Why: a map drive is recorded under one light; the car that localizes later drives under another. With
    ``strength`` 1: gamma in exp(+-0.4), gain in [0.7, 1.3], per-channel gain in [0.9, 1.1].
    """
    import torch

    if strength <= 0:
        return rgb
    gamma, gain, wb = (torch.from_numpy(v).to(rgb) for v in _photometric_draw(rng, rgb.shape[0], strength))
    return _in_unit_range(rgb, lambda u: u.clamp(0, 1) ** gamma.view(-1, 1, 1, 1) * gain.view(-1, 1, 1, 1) * wb.view(-1, 3, 1, 1))


def flip_pairs(rgb, depth, rng: np.random.Generator, prob: float):
    """Mirror (camera image, depth image) pairs left-right together with probability ``prob``.

    A mirrored pair is still a consistent pair (the same mirrored place seen by both sensors), so it is
    a new training place for free.
    """
    import torch

    if prob <= 0:
        return rgb, depth
    f = torch.from_numpy(flip_mask(rng, len(rgb), prob)).to(rgb.device)
    return (torch.where(f.view(-1, 1, 1, 1), rgb.flip(3), rgb), torch.where(f.view(-1, 1, 1, 1), depth.flip(3), depth))


def cast_shadows(rgb, rng: np.random.Generator, prob: float):
    """Darken 1-3 random slanted bands of a camera image with probability ``prob`` (cast shadows).

    Why: the sun moves between the map drive and the drive that localizes, and with it every shadow
    on the road and the facades; global exposure jitter cannot teach that. Each band: a random
    position and slant, 5-50 % of the width, from a random height down to the bottom, 0.35-0.7 x dark.
    Measured (tiny, 5 min, bf16): drive-1 revisit recall@1 0.443 -> 0.546 with prob 0.6.
    """
    import torch

    b, _c, h, w = rgb.shape
    gain = _shadow_gain(rng, b, h, w, prob)
    if gain is None:
        return rgb
    return _in_unit_range(rgb, lambda u: u * torch.from_numpy(gain).to(rgb))


def relight_facades(rgb, rng: np.random.Generator, prob: float):
    """Scale 2-6 random vertical segments of a camera image by gains in [0.55, 1.45] with probability ``prob``.

    Why: when the sun moves, facades that faced it fall into shade and shaded ones light up; a street
    seen under another sun is mostly that, column by column (buildings stand side by side). Segment
    edges are softened over ~4 % of the width so the network cannot key on the seams. Measured (tiny,
    50 epochs, same seed, with the shadows): drive-1 revisit recall@1 per image 0.382 -> 0.458 with prob 0.6.
    """
    import torch

    b, _c, _h, w = rgb.shape
    gains = _relight_gain(rng, b, w, prob)
    if gains is None:
        return rgb
    gain = torch.from_numpy(gains).to(rgb).view(b, 1, 1, w)
    return _in_unit_range(rgb, lambda u: u * gain)
