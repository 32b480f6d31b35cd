"""FoV-overlap crop window, depth/RGB crop+resize without mixing, and K after crop."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.errors import CalibrationError
from stages.fov.crop import R_CAM_LIDAR_LEVEL, crop_K, crop_resize_depth, crop_resize_rgb, fov_crop_window
from stages.fov.project import project_lidar

K_KITTI = np.array([[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]])
W, H = 1242, 375


def _T(pitch_up_deg=0.0, t=(0.06, -0.08, -0.27)):
    """LiDAR -> camera, the camera pitched up by ``pitch_up_deg`` about its x axis."""
    T = np.eye(4)
    # Camera y points down: pitching the camera up turns the scene by -pitch about camera x
    # (the LiDAR's forward axis then appears below the image centre).
    T[:3, :3] = Rotation.from_euler("x", -pitch_up_deg, degrees=True).as_matrix() @ R_CAM_LIDAR_LEVEL
    T[:3, 3] = t
    return T


def sweep_top(K, width, T, elev_deg):
    """Independent check: project the +elev cone of directions and take ceil of the lowest image row hit."""
    az = np.deg2rad(np.linspace(-89, 89, 200_001))
    e = np.deg2rad(elev_deg)
    d = np.stack([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.full_like(az, np.sin(e))])
    c = T[:3, :3] @ d
    front = c[2] > 0
    u = K[0, 0] * c[0, front] / c[2, front] + K[0, 2]
    v = K[1, 1] * c[1, front] / c[2, front] + K[1, 2]
    inside = (u >= 0) & (u <= width)
    return math.ceil(v[inside].max())


def test_kitti_like_level_window_by_hand():
    expected_top = math.ceil(172.9 - 721.5 * math.tan(math.radians(5.0)))  # ceil(109.777) = 110
    assert expected_top == 110
    assert fov_crop_window(K_KITTI, W, H, _T(), 5.0) == (110, 375)
    assert fov_crop_window(K_KITTI, W, H, None, 5.0) == (110, 375)  # camera-only: LiDAR level with camera
    assert sweep_top(K_KITTI, W, _T(), 5.0) == 110
    # Paper's 5 deg is configurable: at 2 deg the horizon row is ceil(172.9 - 721.5 tan 2deg) = 148.
    assert fov_crop_window(K_KITTI, W, H, _T(), 2.0) == (math.ceil(172.9 - 721.5 * math.tan(math.radians(2.0))), 375)


@pytest.mark.parametrize("pitch", [-3.0, 2.0, 6.0])
def test_pitched_camera_matches_independent_sweep(pitch):
    top, bottom = fov_crop_window(K_KITTI, W, H, _T(pitch), 5.0)
    assert bottom == H
    assert top == sweep_top(K_KITTI, W, _T(pitch), 5.0)


def test_pitch_numbers():
    # Camera pitched up 2 deg: the 5 deg direction sits 3 deg above the optical axis at the centre
    # column, lower at the edges (the cone bends up there), so the centre decides.
    assert fov_crop_window(K_KITTI, W, H, _T(2.0), 5.0)[0] == math.ceil(172.9 - 721.5 * math.tan(math.radians(3.0)))
    # Pitched down 30 deg: the whole image is below 5 deg elevation.
    assert fov_crop_window(K_KITTI, W, H, _T(-30.0), 5.0) == (0, 375)


def test_camera_looking_at_the_sky_is_a_calibration_error():
    with pytest.raises(CalibrationError, match=r"the camera sees nothing below the LiDAR's max elevation \(5.0 deg\)"):
        fov_crop_window(K_KITTI, W, H, _T(60.0), 5.0)


def test_crop_resize_depth_hand_numbers():
    # 1x3 -> 1x2 (ratio 1.5): source centres 0.5, 1.5, 2.5 fall in output cells 0, 1, 1.
    assert crop_resize_depth(np.array([[5, 0, 7]], np.float32), (0, 1), 2, 1).tolist() == [[5, 7]]
    assert crop_resize_depth(np.array([[0, 3, 7]], np.float32), (0, 1), 2, 1).tolist() == [[0, 3]]
    # A valid pixel next to an empty one stays itself (an area average would give 5).
    assert crop_resize_depth(np.array([[10, 0]], np.float32), (0, 1), 1, 1).tolist() == [[10]]
    d = np.array([[0, 0, 9, 0], [0, 0, 0, 0], [4, 6, 0, 0], [0, 5, 0, 0]], np.float32)
    np.testing.assert_array_equal(crop_resize_depth(d, (0, 4), 2, 2), [[0, 9], [4, 0]])
    np.testing.assert_array_equal(crop_resize_depth(d, (2, 4), 2, 1), [[4, 0]])  # rows 2..3 only


def test_crop_resize_depth_never_mixes():
    rng = np.random.default_rng(3)
    src = np.where(rng.random((265, W)) < 0.05, rng.uniform(1, 80, (265, W)), 0).astype(np.float32)
    full = np.vstack([np.full((110, W), 3.0, np.float32), src])  # rows above the window must not leak
    out = crop_resize_depth(full, (110, 375), 800, 128)
    assert out.shape == (128, 800) and out.dtype == np.float32
    values = out[out > 0]
    assert np.isin(values, src[src > 0]).all()
    assert 3.0 not in values
    # Every output pixel = min over the source pixels whose centres it covers (brute force on a block).
    rows = ((2 * np.arange(265) + 1) * 128) // (2 * 265)
    cols = ((2 * np.arange(W) + 1) * 800) // (2 * W)
    for oy, ox in [(0, 0), (5, 17), (64, 400), (127, 799)]:
        block = src[np.ix_(rows == oy, cols == ox)]
        expected = block[block > 0].min() if (block > 0).any() else 0.0
        assert out[oy, ox] == expected
    # Upsampling (not used by the paper preset) still takes source values only.
    up = crop_resize_depth(np.array([[2, 0], [0, 8]], np.float32), (0, 2), 4, 4)
    np.testing.assert_array_equal(up, [[2, 2, 0, 0], [2, 2, 0, 0], [0, 0, 8, 8], [0, 0, 8, 8]])


def test_crop_K_matches_cropped_projection():
    window = (110, 375)
    Kc = crop_K(K_KITTI, window, W, 800, 128)
    np.testing.assert_allclose(
        Kc,
        [[721.5 * 800 / W, 0, 609.6 * 800 / W], [0, 721.5 * 128 / 265, (172.9 - 110) * 128 / 265], [0, 0, 1]],
    )
    # A point's continuous pixel scales exactly: projecting with Kc = cropping+scaling the full projection.
    pts = np.array([[20.0, 3.0, -1.0], [8.0, -2.5, 0.3]], np.float32)
    T = _T(t=(0, 0, 0))
    full = (K_KITTI @ (T[:3, :3] @ pts.T.astype(np.float64))).T
    uv_full = full[:, :2] / full[:, 2:]
    crop = (Kc @ (T[:3, :3] @ pts.T.astype(np.float64))).T
    uv_crop = crop[:, :2] / crop[:, 2:]
    np.testing.assert_allclose(uv_crop[:, 0], uv_full[:, 0] * 800 / W)
    np.testing.assert_allclose(uv_crop[:, 1], (uv_full[:, 1] - 110) * 128 / 265)
    assert project_lidar(pts, Kc, T, 800, 128).in_image.all()


def test_crop_resize_rgb():
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:110] = 255  # the cut part
    rgb[110:] = (10, 20, 30)
    out = crop_resize_rgb(rgb, (110, 375), 800, 128)
    assert out.shape == (128, 800, 3) and out.dtype == np.uint8
    assert (out == np.array([10, 20, 30], np.uint8)).all()
