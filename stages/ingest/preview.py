"""Preview images of keyframes for a person to look at: RGB over its depth (colour-mapped) and mask."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from schemas.shard import MASK_INTERPOLATED, MASK_MEASURED, KeyframeRecord


def depth_colormap(depth_m: np.ndarray, max_m: float = 60.0) -> np.ndarray:
    """(H,W) metres -> (H,W,3) uint8 RGB, near = warm, far = cool, empty = black."""
    valid = depth_m > 0
    scaled = np.clip(1.0 - depth_m / max_m, 0, 1) * 255
    colour = cv2.applyColorMap(scaled.astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    colour[~valid] = 0
    return colour


def keyframe_panel(rec: KeyframeRecord) -> np.ndarray:
    """One keyframe: cropped RGB, completed depth, and the mask (white measured, grey interpolated)."""
    mask_rgb = np.zeros(rec.rgb.shape, np.uint8)
    mask_rgb[rec.mask == MASK_MEASURED] = 255
    mask_rgb[rec.mask == MASK_INTERPOLATED] = 110
    overlay = rec.rgb.copy()
    measured = rec.mask == MASK_MEASURED
    overlay[measured] = depth_colormap(rec.depth_m)[measured]
    gap = np.full((4, rec.rgb.shape[1], 3), 255, np.uint8)
    return np.vstack([rec.rgb, gap, overlay, gap, depth_colormap(rec.depth_m), gap, mask_rgb])


def preview_sheet(records: Sequence[KeyframeRecord], max_width: int = 1600) -> np.ndarray:
    """Panels of several keyframes side by side (resized to fit ``max_width``), RGB uint8."""
    panels = [keyframe_panel(r) for r in records]
    h = max(p.shape[0] for p in panels)
    panels = [np.pad(p, ((0, h - p.shape[0]), (0, 8), (0, 0)), constant_values=255) for p in panels]
    sheet = np.hstack(panels)
    if sheet.shape[1] > max_width:
        scale = max_width / sheet.shape[1]
        sheet = cv2.resize(sheet, (max_width, int(sheet.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    return sheet
