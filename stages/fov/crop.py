"""FoV-overlap crop window from calibration, crop + resize of RGB and depth, and the matching K.

Pixel convention as in ``stages.fov.project``: pixel (r, c) covers [c, c+1) x [r, r+1). Resizing maps
continuous coordinates by pure scaling (u' = u * out_w / src_w), which is what cv2.resize does in this
edge convention, so ``crop_K`` needs no half-pixel terms.
"""
from __future__ import annotations

import functools

import cv2
import numpy as np

from schemas.errors import CalibrationError, InputError
from stages.fov.project import check_calibration

# LiDAR frame assumed when a drive has no LiDAR (camera-only at localize time): level with the camera,
# x forward = camera z, y left = -camera x, z up = -camera y. Rows of R_cam_lidar map LiDAR -> camera.
R_CAM_LIDAR_LEVEL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def fov_crop_window(
    K: np.ndarray, width: int, height: int, T_cam_lidar: np.ndarray | None, max_elevation_deg: float
) -> tuple[int, int]:
    """Rows ``[top, bottom)`` of the image that the LiDAR sees: rows above its max elevation are cut.

    Every pixel corner (u, v) on the integer grid is turned into a viewing direction in the LiDAR
    frame (rotation only: the LiDAR-camera offset is negligible for the far field that decides the
    horizon) and its elevation atan2(z, hypot(x, y)) compared with ``max_elevation_deg``. ``top`` is
    the first row below the last row that has any corner above that elevation, i.e. the maximum over
    columns of the row where the +max-elevation direction crosses the image, rounded up (ceil) so no
    kept pixel looks above the LiDAR. ``bottom`` is ``height``: cameras on vehicles do not look lower
    than the LiDAR's lowest beam (KITTI: -24.8 deg), so the bottom is not cut.
    ``T_cam_lidar=None``: a LiDAR level with the camera is assumed (``R_CAM_LIDAR_LEVEL``).

    Raises:
        CalibrationError: the window is empty (the camera looks entirely above the LiDAR's view).
    """
    K, T_cam_lidar = check_calibration(K, T_cam_lidar)
    R_cam_lidar = R_CAM_LIDAR_LEVEL if T_cam_lidar is None else T_cam_lidar[:3, :3]
    # Ingest calls this once per keyframe with the drive's one calibration: cache on the exact values.
    R = np.ascontiguousarray(R_cam_lidar, dtype=np.float64)
    return _window(K.tobytes(), R.tobytes(), int(width), int(height), float(max_elevation_deg))


@functools.lru_cache(maxsize=64)
def _window(K_bytes: bytes, R_bytes: bytes, width: int, height: int, max_elevation_deg: float) -> tuple[int, int]:
    K = np.frombuffer(K_bytes, dtype=np.float64).reshape(3, 3)
    R_cam_lidar = np.frombuffer(R_bytes, dtype=np.float64).reshape(3, 3)
    us = np.arange(width + 1, dtype=np.float64)
    vs = np.arange(height + 1, dtype=np.float64)
    # Camera rays through the corners: K^-1 [u, v, 1]; then into the LiDAR frame with R^T.
    Kinv_lidar = R_cam_lidar.T @ np.linalg.inv(K)
    col = Kinv_lidar[:, 0][:, None] * us[None, :] + Kinv_lidar[:, 2][:, None]  # (3, W+1)
    row = Kinv_lidar[:, 1][:, None] * vs[None, :]  # (3, H+1)
    d = col[:, None, :] + row[:, :, None]  # (3, H+1, W+1)
    elevation = np.arctan2(d[2], np.hypot(d[0], d[1]))
    above = np.any(elevation > np.deg2rad(max_elevation_deg), axis=1)  # (H+1,) per corner row v
    # Pixel row r has its corners on corner rows r and r+1; it is cut if any of them looks above.
    bad_rows = above[:-1] | above[1:]
    top = int(np.flatnonzero(bad_rows)[-1]) + 1 if np.any(bad_rows) else 0
    bottom = int(height)
    if top >= bottom:
        raise CalibrationError(
            f"the camera sees nothing below the LiDAR's max elevation ({max_elevation_deg} deg): "
            f"empty FoV crop for K={np.round(K, 3).tolist()}; check the extrinsic T_cam_lidar "
            "or fov.lidar_max_elevation_deg"
        )
    return int(top), bottom


def crop_resize_rgb(rgb: np.ndarray, window: tuple[int, int], out_w: int, out_h: int) -> np.ndarray:
    """Rows ``window`` of ``rgb`` (H, W, 3) uint8, resized to ``out_h`` x ``out_w`` with INTER_AREA."""
    top, bottom = window
    if rgb.ndim != 3 or rgb.shape[2] != 3 or not (0 <= top < bottom <= rgb.shape[0]):
        raise InputError(f"image of shape {rgb.shape} does not fit the crop window rows [{top}, {bottom})")
    return cv2.resize(np.ascontiguousarray(rgb[top:bottom]), (int(out_w), int(out_h)), interpolation=cv2.INTER_AREA)


def _cell_of_source(n_src: int, n_out: int) -> np.ndarray:
    """Output cell of each source cell: the one containing its centre, ``floor((s + 0.5) * n_out / n_src)``.

    Integer arithmetic, so the boundaries are exact whatever the ratio.
    """
    s = np.arange(n_src, dtype=np.int64)
    return ((2 * s + 1) * n_out) // (2 * n_src)


def _min_pool_axis(a: np.ndarray, n_out: int, axis: int) -> np.ndarray:
    """Min over the source cells each output cell covers along ``axis`` (inf = empty), any ratio.

    An output cell covers the source cells whose centres fall in it; when upsampling leaves an output
    cell without any, it takes the source cell under its own centre.
    """
    n_src = a.shape[axis]
    owner = _cell_of_source(n_src, n_out)
    o = np.arange(n_out, dtype=np.int64)
    start = np.searchsorted(owner, o, side="left")
    stop = np.searchsorted(owner, o, side="right")
    empty = stop <= start
    start[empty] = np.minimum(((2 * o[empty] + 1) * n_src) // (2 * n_out), n_src - 1)
    stop[empty] = start[empty] + 1
    width = int((stop - start).max())
    idx = start[:, None] + np.arange(width)[None, :]  # (n_out, width)
    valid = idx < stop[:, None]
    idx = np.minimum(idx, n_src - 1)
    g = np.take(a, idx.reshape(-1), axis=axis)
    shape = list(a.shape)
    shape[axis : axis + 1] = [n_out, width]
    g = g.reshape(shape)
    vshape = [1] * len(shape)
    vshape[axis], vshape[axis + 1] = n_out, width
    g = np.where(valid.reshape(vshape), g, np.inf)
    return g.min(axis=axis + 1)


def crop_resize_depth(depth_m: np.ndarray, window: tuple[int, int], out_w: int, out_h: int) -> np.ndarray:
    """Crop rows ``window`` of a sparse depth image and resize it without mixing valid and empty pixels.

    An output pixel takes the minimum (nearest, foreground) valid depth among the source pixels whose
    centres it covers, or 0 (empty) if none of them is valid; no value is ever averaged, so every
    output depth is one of the source depths. (When upsampling, an output pixel covering no source
    centre takes the source pixel under its own centre.)
    """
    top, bottom = window
    if depth_m.ndim != 2 or not (0 <= top < bottom <= depth_m.shape[0]):
        raise InputError(f"depth of shape {depth_m.shape} does not fit the crop window rows [{top}, {bottom})")
    out_w, out_h = int(out_w), int(out_h)
    src = np.asarray(depth_m[top:bottom], dtype=np.float32)
    src_h, src_w = src.shape
    if out_w <= src_w and out_h <= src_h:
        # Downsampling (the usual case): every source pixel has exactly one owner, and LiDAR depth is
        # sparse, so scatter just the valid pixels with a z-buffer min (measured ~10x faster than pooling).
        flat = src.reshape(-1)
        hit = np.flatnonzero(flat > 0)
        r, c = np.divmod(hit, src_w)
        cell = _cell_of_source(src_h, out_h)[r] * out_w + _cell_of_source(src_w, out_w)[c]
        out = np.full(out_h * out_w, np.inf, dtype=np.float32)
        np.minimum.at(out, cell, flat[hit])
        out = out.reshape(out_h, out_w)
    else:
        a = np.where(src > 0, src, np.float32(np.inf))
        out = _min_pool_axis(_min_pool_axis(a, out_w, axis=1), out_h, axis=0)
    out[np.isinf(out)] = 0.0
    return out.astype(np.float32, copy=False)


def crop_K(K: np.ndarray, window: tuple[int, int], src_w: int, out_w: int, out_h: int) -> np.ndarray:
    """Intrinsics after cropping rows ``window`` and resizing to ``out_w`` x ``out_h``."""
    K, _ = check_calibration(K)
    top, bottom = window
    sx = out_w / float(src_w)
    sy = out_h / float(bottom - top)
    out = K.copy()
    out[1, 2] -= top  # rows above `top` are gone
    out[0, :] *= sx  # fx, skew, cx
    out[1, :] *= sy  # fy, cy
    return out
