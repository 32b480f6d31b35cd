"""Image -> network input: resizing (RGB area-averaged, depth validity-aware) and normalisation.

RGB: scaled to [0, 1], then ImageNet mean/std normalised (what a torchvision backbone expects).

Depth: metres are clipped to ``[depth_min_m, depth_max_m]`` and mapped linearly and *inverted* to
``[1, 0]`` (near = 1, max range = 0), so that an empty pixel (no LiDAR return: sky, beyond range) takes
``depth_empty_value`` (0 by default), the value of "as far as the sensor sees", instead of looking like a
very near surface. The one-channel map is then normalised with the grey ImageNet statistics and either
replicated to three channels (``depth_input = 'replicate3'``, the same stem as RGB) or fed to a separate
one-channel stem (``'stem1'``).

Depth is downsized validity-aware: each output pixel takes the minimum of the *valid* (> 0) input depths
in its cell (the nearest surface wins, as in the z-buffer), empty only when its whole cell is empty.
"""
from __future__ import annotations

import cv2
import numpy as np

from schemas.config import ModelConfig

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
_RGB_SCALE = (1.0 / (255.0 * IMAGENET_STD)).astype(np.float32).reshape(1, 3, 1, 1)
_RGB_OFFSET = (IMAGENET_MEAN / IMAGENET_STD).astype(np.float32).reshape(1, 3, 1, 1)
GREY_MEAN = float(IMAGENET_MEAN.mean())
GREY_STD = float(IMAGENET_STD.mean())


def resize_rgb(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 -> (height, width, 3) uint8 with INTER_AREA (no-op when already that size)."""
    if rgb.shape[:2] == (height, width):
        return rgb
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)


def resize_depth_min(depth_m: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float depth (0 = empty) -> (height, width): min of the valid depths of each cell.

    Upsizing falls back to nearest-neighbour (a cell then holds a single input pixel).
    """
    H, W = depth_m.shape
    if (H, W) == (height, width):
        return depth_m.astype(np.float32, copy=False)
    d = np.where(depth_m > 0, depth_m, np.inf).astype(np.float32)
    rows = np.floor(np.arange(height) * H / height).astype(np.intp)
    cols = np.floor(np.arange(width) * W / width).astype(np.intp)
    d = np.minimum.reduceat(d, rows, axis=0)
    d = np.minimum.reduceat(d, cols, axis=1)
    return np.where(np.isfinite(d), d, 0.0).astype(np.float32)


def rgb_to_input(rgb: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """(B, H, W, 3) uint8 -> (B, 3, h, w) float32 normalised network input."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be (B, H, W, 3) uint8, got shape {rgb.shape}")
    if rgb.shape[1:3] != (cfg.input_height, cfg.input_width):
        rgb = np.stack([resize_rgb(im, cfg.input_width, cfg.input_height) for im in rgb])
    # transpose the uint8 bytes, then one scale and one offset in place: 9x faster than float maths
    # before the transpose (the trainer calls this every step)
    out = np.ascontiguousarray(rgb.transpose(0, 3, 1, 2)).astype(np.float32)
    out *= _RGB_SCALE
    out -= _RGB_OFFSET
    return out


def depth_to_unit(depth_m: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """Depth metres -> [0, 1] (near = 1, far = 0), empty pixels -> ``depth_empty_value``."""
    span = max(cfg.depth_max_m - cfg.depth_min_m, 1e-6)
    # in place on one float32 copy (the trainer calls this every step)
    unit = np.clip(depth_m, cfg.depth_min_m, cfg.depth_max_m).astype(np.float32)
    unit -= np.float32(cfg.depth_max_m)
    unit *= np.float32(-1.0 / span)
    unit[~(depth_m > 0)] = cfg.depth_empty_value
    return unit


def depth_to_input(depth_m: np.ndarray, cfg: ModelConfig) -> np.ndarray:
    """(B, H, W) float32 metres (0 = empty) -> (B, 3 or 1, h, w) float32 network input."""
    depth_m = np.asarray(depth_m, dtype=np.float32)
    if depth_m.ndim != 3:
        raise ValueError(f"depth_m must be (B, H, W) float32, got shape {depth_m.shape}")
    if depth_m.shape[1:] != (cfg.input_height, cfg.input_width):
        depth_m = np.stack([resize_depth_min(im, cfg.input_width, cfg.input_height) for im in depth_m])
    x = depth_to_unit(depth_m, cfg)
    x -= np.float32(GREY_MEAN)
    x /= np.float32(GREY_STD)
    channels = 3 if cfg.depth_input == "replicate3" else 1
    out = np.empty((len(x), channels) + x.shape[1:], np.float32)
    out[:] = x[:, None]
    return out
