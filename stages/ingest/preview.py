"""Preview images of keyframes for a person to look at: RGB over its depth (colour-mapped) and mask."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from schemas.shard import MASK_INTERPOLATED, MASK_MEASURED, KeyframeRecord
from stages.sources.rectify import rectified_images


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


def preview_from_log(log, index, cfg, n_frames: int = 3) -> np.ndarray:
    """Run the ingest plan and FoV transform on ``n_frames`` keyframes spread over the drive; sheet RGB."""
    from stages.fov.transform import fov_transform
    from stages.ingest.run import plan_keyframes

    plan = plan_keyframes(index, cfg)
    picks = np.unique(np.linspace(0, len(plan.cam_idx) - 1, num=min(n_frames, len(plan.cam_idx))).round().astype(int))
    cam_refs = [index.camera[plan.cam_idx[i]] for i in picks]
    lidar_refs = [index.lidar[plan.lidar_idx[i]] for i in picks]
    records = []
    images = rectified_images(log.read_images(cam_refs), index.camera_calibration)
    for (cam_ref, rgb), (_, xyz) in zip(images, log.read_clouds(lidar_refs)):
        fov = fov_transform(rgb, xyz, index.camera_calibration.K, index.T_cam_lidar, cfg.fov)
        records.append(KeyframeRecord(
            drive_id="", keyframe_index=0, frame_index=cam_ref.index, stamp_ns=cam_ref.stamp_ns, lidar_stamp_ns=0,
            travelled_m=0.0, T_world_cam=np.eye(4), T_world_lidar=np.eye(4), T_cam_lidar=index.T_cam_lidar,
            K=fov.K, rgb=fov.rgb, depth_m=fov.depth_m, mask=fov.mask, scan_xyz=fov.scan_xyz,
            crop_top=fov.crop_top, crop_bottom=fov.crop_bottom, source_width=rgb.shape[1], source_height=rgb.shape[0],
            K_source=index.camera_calibration.K, world_frame="", source="", camera_topic="", lidar_topic=""))
    return preview_sheet(records)
