"""The FoV transform (paper section III-A): a LiDAR scan + camera image -> cropped RGB + completed depth.

Composition: FoV-overlap crop window -> K of the cropped + resized image -> project the cloud straight
into the output image with it (nearest range wins a pixel, so valid and empty depths never mix) ->
complete the depth at output resolution (eq. 2) -> mask; RGB is cropped and area-resized.

Projecting with the output K instead of min-pooling a full-resolution projection matters when the
output is narrower than the source: a min-pool cell that covers a single source column stays empty
wherever the LiDAR's azimuth step skipped that column, leaving periodic empty columns that the
column-wise completion cannot fill; the points themselves land on every output column. It also makes
ingest and training-time re-projection (:func:`reproject_depth`) one and the same projection. Localize uses :func:`crop_camera_image` (same window rule, images only);
training re-projects stored scans with augmentation through :func:`reproject_depth`.

:func:`render_view` is the one projection + z-buffer + completion of every depth image: the real camera's
(yaw 0, from :func:`fov_transform`), a virtual view's (the same camera yawed, ``stages.fov.views``) and
training's re-projections all go through it with the cropped intrinsics.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.config import FovConfig
from schemas.errors import CalibrationError, InputError
from schemas.shard import MASK_EMPTY
from stages.fov.complete import complete_depth
from stages.fov.crop import crop_K, crop_resize_rgb, fov_crop_window
from stages.fov.project import check_calibration, project_lidar
from stages.fov.views import T_camview_cam, bounded_scan


@dataclass
class FovResult:
    """One FoV-transformed frame. ``K`` is the intrinsics of the cropped and resized images."""

    rgb: np.ndarray  # (out_h, out_w, 3) uint8
    depth_m: np.ndarray  # (out_h, out_w) float32, 0 = empty
    mask: np.ndarray  # (out_h, out_w) uint8: MASK_EMPTY / MASK_MEASURED / MASK_INTERPOLATED
    K: np.ndarray  # (3, 3)
    crop_top: int
    crop_bottom: int
    # (N, 3) float32, LiDAR frame: the points (within max_depth_m) whose projection lands in the crop window
    cloud_in_frustum: np.ndarray
    # (M, 3) float32, LiDAR frame: the bounded full scan (views.bounded_scan) the depth was rendered from
    scan_xyz: np.ndarray | None = None


def _check_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"camera image must be (H, W, 3) uint8 RGB, got shape {rgb.shape} dtype {rgb.dtype}")
    return rgb


def _finish(depth_m: np.ndarray, cfg: FovConfig) -> tuple[np.ndarray, np.ndarray]:
    """Complete at output resolution and drop depths beyond ``max_depth_m`` (empty in depth and mask)."""
    depth, mask = complete_depth(depth_m, cfg.completion_search_px, cfg.completion_sigma_m)
    far = depth > cfg.max_depth_m
    depth[far] = 0.0
    mask[far] = MASK_EMPTY
    return depth, mask


def _cloud(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise InputError(f"point cloud must be (N, 3), got shape {p.shape}")
    return p[:, :3]


def fov_transform(
    rgb: np.ndarray, points_lidar: np.ndarray, K: np.ndarray, T_cam_lidar: np.ndarray, cfg: FovConfig
) -> FovResult:
    """Camera image + LiDAR scan (LiDAR frame) -> cropped, resized RGB and completed depth (section III-A)."""
    rgb = _check_rgb(rgb)
    K, T_cam_lidar = check_calibration(K, T_cam_lidar)
    if T_cam_lidar is None:
        raise CalibrationError(
            "no LiDAR->camera extrinsic (T_cam_lidar) for the FoV transform; "
            "record /tf_static with both frames or give KITTI calib_velo_to_cam.txt"
        )
    height, width = rgb.shape[:2]
    window = fov_crop_window(K, width, height, T_cam_lidar, cfg.lidar_max_elevation_deg)
    top, bottom = window
    # Points beyond max_depth_m are dropped before projection so they neither win a pixel nor anchor
    # an interpolation (the mask's "empty beyond max depth" then holds by construction); so are the ego
    # vehicle's. Projecting into the output image drops points above the window, so `in_image` is exactly
    # the cloud in the cropped frustum.
    pts = bounded_scan(points_lidar, cfg)
    K_out = crop_K(K, window, width, cfg.out_width, cfg.out_height)
    depth, mask, in_image = render_view(pts, K_out, T_cam_lidar, cfg.out_width, cfg.out_height, cfg)
    return FovResult(
        rgb=crop_resize_rgb(rgb, window, cfg.out_width, cfg.out_height),
        depth_m=depth,
        mask=mask,
        K=K_out,
        crop_top=int(top),
        crop_bottom=int(bottom),
        cloud_in_frustum=np.compress(in_image, pts, axis=0),  # pts is contiguous float32 already
        scan_xyz=pts,
    )


def render_view(
    points_lidar: np.ndarray, K_crop: np.ndarray, T_cam_lidar: np.ndarray, out_w: int, out_h: int,
    cfg: FovConfig, yaw_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth image of the camera yawed by ``yaw_deg`` about the vehicle's up axis (0 = the camera itself).

    Same intrinsics ``K_crop`` (of the cropped, resized image), position and resolution as the real
    camera; projection with z-buffer (nearest range wins), completion (eq. 2) and the max-depth cut as
    for the real view. Pixel value: range ``||p||`` in the LiDAR frame.

    Returns:
        ``(depth_m, mask, in_image)``: (out_h, out_w) float32 and uint8, and (N,) bool for the points used.
    """
    T_view_lidar = T_camview_cam(T_cam_lidar, yaw_deg) @ np.asarray(T_cam_lidar, dtype=np.float64)
    projected = project_lidar(_cloud(points_lidar), K_crop, T_view_lidar, int(out_w), int(out_h), max_range_m=cfg.max_depth_m)
    depth, mask = _finish(projected.depth_m, cfg)
    return depth, mask, projected.in_image


def cloud_in_view(points_lidar: np.ndarray, K_crop: np.ndarray, T_cam_lidar: np.ndarray, out_w: int, out_h: int,
                  cfg: FovConfig | None) -> np.ndarray:
    """The points of a scan that land in the real camera's cropped image (within ``max_depth_m``; ``cfg``
    None: at any range), float32."""
    p = _cloud(points_lidar)
    max_range_m = float("inf") if cfg is None else cfg.max_depth_m
    hit = project_lidar(p, K_crop, T_cam_lidar, int(out_w), int(out_h), max_range_m=max_range_m).in_image
    return np.ascontiguousarray(p[hit], dtype=np.float32)


def crop_camera_image(
    rgb: np.ndarray, K: np.ndarray, T_cam_lidar: np.ndarray | None, cfg: FovConfig
) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Crop + resize a camera image as ingest does (for localize): ``(rgb_out, K_out, (top, bottom))``.

    ``T_cam_lidar=None`` (camera-only drive): the window assumes a LiDAR level with the camera.
    """
    rgb = _check_rgb(rgb)
    height, width = rgb.shape[:2]
    window = fov_crop_window(K, width, height, T_cam_lidar, cfg.lidar_max_elevation_deg)
    rgb_out = crop_resize_rgb(rgb, window, cfg.out_width, cfg.out_height)
    return rgb_out, crop_K(K, window, width, cfg.out_width, cfg.out_height), window


def reproject_depth(
    cloud_xyz: np.ndarray,
    K_crop: np.ndarray,
    T_cam_lidar: np.ndarray,
    out_w: int,
    out_h: int,
    cfg: FovConfig,
    R_aug: np.ndarray | None = None,
    t_aug: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Project a stored cloud straight into the cropped image with ``K_crop``, then complete (eq. 2).

    For training-time augmentation (paper: rotate the cloud +-5 deg, shift +-0.1 m): the points are
    first moved in the LiDAR frame, ``p' = R_aug p + t_aug``, and the pixel value is ``||p'||``.

    Returns:
        ``(depth_m, mask)`` of shape (out_h, out_w).
    """
    p = _cloud(cloud_xyz)
    if R_aug is not None or t_aug is not None:
        p64 = p.astype(np.float64)
        if R_aug is not None:
            p64 = np.einsum("ij,kj->ik", p64, np.asarray(R_aug, dtype=np.float64))  # p R^T, no BLAS
        if t_aug is not None:
            p64 = p64 + np.asarray(t_aug, dtype=np.float64).reshape(1, 3)
        p = p64.astype(np.float32)
    depth, mask, _ = render_view(p, K_crop, T_cam_lidar, out_w, out_h, cfg)
    return depth, mask
