"""The composed FoV transform, the localize-time image crop and training-time re-projection."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.config import FovConfig
from schemas.errors import InputError
from schemas.shard import MASK_EMPTY, MASK_INTERPOLATED, MASK_MEASURED
from stages.fov.crop import R_CAM_LIDAR_LEVEL, crop_K
from stages.fov.transform import crop_camera_image, fov_transform, reproject_depth

K = np.array([[100.0, 0, 80], [0, 100.0, 50], [0, 0, 1]])
W, H = 160, 100
CFG = FovConfig(out_width=80, out_height=29, completion_search_px=4, completion_sigma_m=1.0, max_depth_m=80.0)
T = np.eye(4)
T[:3, :3] = R_CAM_LIDAR_LEVEL  # LiDAR at the camera centre, level


def _wall():
    """A wall 10 m ahead scanned by 'beams' every 0.25 m in height, plus a far point and a high point."""
    y, z = np.meshgrid(np.arange(-8, 8, 0.02), np.arange(-3, 0.5, 0.25))
    wall = np.stack([np.full(y.size, 10.0), y.ravel(), z.ravel()], axis=1)
    extra = np.array([[90.0, 0.0, -5.0], [10.0, 0.0, 3.0]])  # beyond max depth; above the crop
    return np.vstack([wall, extra]).astype(np.float32)


def _rgb():
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[..., 0] = np.arange(W, dtype=np.uint8)[None, :]
    rgb[..., 1] = np.arange(H, dtype=np.uint8)[:, None]
    return rgb


def test_fov_transform_numbers():
    pts = _wall()
    r = fov_transform(_rgb(), pts, K, T, CFG)
    assert (r.crop_top, r.crop_bottom) == (math.ceil(50 - 100 * math.tan(math.radians(5))), 100) == (42, 100)
    assert r.rgb.shape == (29, 80, 3) and r.depth_m.shape == r.mask.shape == (29, 80)
    np.testing.assert_allclose(r.K, crop_K(K, (42, 100), W, 80, 29))
    ranges = np.linalg.norm(pts.astype(np.float64), axis=1).astype(np.float32)
    measured = r.depth_m[r.mask == MASK_MEASURED]
    assert np.isin(measured, ranges).all()  # measured pixels are ranges of real points
    assert measured.min() >= 10.0 and r.depth_m.max() <= math.sqrt(100 + 64 + 9) + 1e-4
    np.testing.assert_array_equal(r.mask == MASK_EMPTY, r.depth_m == 0)
    n_meas, n_int = (r.mask == MASK_MEASURED).sum(), (r.mask == MASK_INTERPOLATED).sum()
    assert n_int > 0 and n_meas > 0
    # The cloud in the frustum: exactly the points landing in rows >= 42 (brute force), far point out.
    c = pts.astype(np.float64) @ R_CAM_LIDAR_LEVEL.T
    u, v = 100 * c[:, 0] / c[:, 2] + 80, 100 * c[:, 1] / c[:, 2] + 50
    expect = (c[:, 2] > 0) & (u >= 0) & (u < W) & (v >= 42) & (v < H) & (ranges <= 80)
    assert r.cloud_in_frustum.dtype == np.float32
    np.testing.assert_array_equal(r.cloud_in_frustum, pts[expect])
    assert not (r.cloud_in_frustum[:, 0] == 90).any() and not (r.cloud_in_frustum[:, 2] == 3).any()


def test_crop_camera_image_matches_ingest_crop():
    r = fov_transform(_rgb(), _wall(), K, T, CFG)
    rgb, K_out, window = crop_camera_image(_rgb(), K, T, CFG)
    assert window == (42, 100)
    np.testing.assert_array_equal(rgb, r.rgb)
    np.testing.assert_allclose(K_out, r.K)
    assert crop_camera_image(_rgb(), K, None, CFG)[2] == (42, 100)  # camera-only drive: level LiDAR assumed
    with pytest.raises(InputError, match=r"camera image must be \(H, W, 3\) uint8 RGB, got shape \(100, 160\)"):
        crop_camera_image(np.zeros((H, W), np.uint8), K, T, CFG)


def test_reproject_depth_with_augmentation():
    Kc = crop_K(K, (42, 100), W, 80, 29)  # fx' = 50, cx' = 40, fy' = 50, cy' = 4
    pts = np.array([[10.0, 0, 0], [85.0, 0, 0]], np.float32)  # the second is beyond max_depth_m
    depth, mask = reproject_depth(pts, Kc, T, 80, 29, CFG)
    assert depth.shape == (29, 80)
    assert depth[4, 40] == 10.0 and np.count_nonzero(depth) == 1 and mask[4, 40] == MASK_MEASURED
    # Yaw +5 deg (to the left): u = 40 - 50 tan 5deg = 35.63 -> column 35; the range is unchanged.
    R = Rotation.from_euler("z", 5, degrees=True).as_matrix()
    depth, _ = reproject_depth(pts, Kc, T, 80, 29, CFG, R_aug=R)
    assert depth[4, 35] == pytest.approx(10.0, abs=1e-5) and np.count_nonzero(depth) == 1
    # Shift 0.1 m forward: range 10.1 m, same pixel.
    depth, _ = reproject_depth(pts, Kc, T, 80, 29, CFG, t_aug=np.array([0.1, 0, 0]))
    assert depth[4, 40] == np.float32(10.1)


def test_bad_inputs_are_refused_with_one_line():
    from schemas.errors import CalibrationError

    with pytest.raises(CalibrationError, match=r"no LiDAR->camera extrinsic \(T_cam_lidar\) for the FoV transform; record /tf_static"):
        fov_transform(_rgb(), _wall(), K, None, CFG)
    with pytest.raises(InputError, match=r"point cloud must be \(N, 3\), got shape \(4, 2\)"):
        fov_transform(_rgb(), np.zeros((4, 2), np.float32), K, T, CFG)
    r = fov_transform(_rgb(), np.zeros((0, 3), np.float32), K, T, CFG)  # empty cloud: empty depth, still a frame
    assert not r.depth_m.any() and (r.mask == MASK_EMPTY).all() and r.cloud_in_frustum.shape == (0, 3)
