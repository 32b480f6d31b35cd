"""Projection of hand-placed LiDAR points: pixels, ranges, z-buffer, dropped points."""
import numpy as np
import pytest

from schemas.errors import CalibrationError, InputError
from stages.fov.crop import R_CAM_LIDAR_LEVEL
from stages.fov.project import project_lidar

K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
W, H = 100, 80


def _T(t=(0.0, 0.0, 1.0)):
    """LiDAR level with the camera (x fwd, y left, z up), camera 1 m behind it along its z: p_cam = R p + t."""
    T = np.eye(4)
    T[:3, :3] = R_CAM_LIDAR_LEVEL
    T[:3, 3] = t
    return T


def test_pixels_and_ranges_in_the_lidar_frame():
    pts = np.array(
        [
            [10, 0, 0],  # cam (0, 0, 11): u = 50, v = 40 -> pixel (40, 50); range 10 (camera z would be 11)
            [10, -2, 1],  # cam (2, -1, 11): u = 68.18, v = 30.91 -> pixel (30, 68); range sqrt(105)
            [10, 5.5, 0],  # u = 0.0 exactly -> column 0 (pixel covers [0, 1))
            [10, -5.5, 0],  # u = 100.0 exactly -> outside (last column covers [99, 100))
        ],
        dtype=np.float32,
    )
    p = project_lidar(pts, K, _T(), W, H)
    assert p.depth_m.shape == (H, W) and p.depth_m.dtype == np.float32
    np.testing.assert_array_equal(p.in_image, [True, True, True, False])
    assert p.depth_m[40, 50] == np.float32(10.0)
    assert p.depth_m[30, 68] == np.float32(np.sqrt(105.0))
    assert p.depth_m[40, 0] == np.float32(np.sqrt(100 + 5.5**2))
    assert np.count_nonzero(p.depth_m) == 3


def test_nearest_point_wins_a_pixel_whatever_the_order():
    near, far = [10, 0, 0], [20, 0, 0]  # both project to (40, 50): cam (0,0,11) and (0,0,21)
    for pts in ([far, near, far], [near, far]):
        p = project_lidar(np.array(pts, dtype=np.float32), K, _T(), W, H)
        assert p.depth_m[40, 50] == 10.0
        assert p.in_image.all()
        assert np.count_nonzero(p.depth_m) == 1


def test_behind_camera_and_outside_image_dropped():
    pts = np.array(
        [
            [-5, 0, 0],  # camera z = -4: behind
            [-1.0005, 0, 0],  # camera z = -0.0005: behind (<= 1 mm)
            [10, -20, 0],  # u = 231: right of the image
            [10, 0, 6],  # v = 40 - 100*6/11 = -14.5: above the image
            [np.nan, 0, 0],
            [3, 0, -0.2],  # cam (0, 0.2, 4): v = 45 -> pixel (45, 50)
        ],
        dtype=np.float32,
    )
    p = project_lidar(pts, K, _T(), W, H)
    np.testing.assert_array_equal(p.in_image, [False, False, False, False, False, True])
    assert np.count_nonzero(p.depth_m) == 1
    assert p.depth_m[45, 50] == np.float32(np.hypot(3, 0.2))


def test_empty_cloud_and_bad_inputs():
    p = project_lidar(np.zeros((0, 3), np.float32), K, _T(), W, H)
    assert p.depth_m.shape == (H, W) and not p.depth_m.any() and p.in_image.shape == (0,)
    with pytest.raises(InputError, match=r"point cloud must be \(N, 3\), got shape \(5,\)"):
        project_lidar(np.zeros(5), K, _T(), W, H)
    with pytest.raises(CalibrationError, match="camera intrinsics K must be a pinhole matrix"):
        project_lidar(np.zeros((1, 3)), np.diag([-1.0, 1, 1]), _T(), W, H)
    with pytest.raises(CalibrationError, match=r"T_cam_lidar must be a finite 4x4 matrix, got shape \(3, 3\)"):
        project_lidar(np.zeros((1, 3)), K, np.eye(3), W, H)


def test_optional_range_and_row_limits():
    pts = np.array([[10, 0, 0], [90, 0, 0], [10, 0, 3]], dtype=np.float32)  # rows 40, 40, 12
    p = project_lidar(pts, K, _T(), W, H, max_range_m=80.0, min_row=13)
    np.testing.assert_array_equal(p.in_image, [True, False, False])
    assert p.depth_m[40, 50] == 10.0 and np.count_nonzero(p.depth_m) == 1
    p = project_lidar(pts, K, _T(), W, H, min_row=12)
    np.testing.assert_array_equal(p.in_image, [True, True, True])  # landed; the far one loses pixel (40, 50)
    assert p.depth_m[12, 50] == np.float32(np.hypot(10, 3))
