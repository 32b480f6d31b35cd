"""Virtual views: the real camera yawed about the up axis, rendered by the same code as the real view."""
import hashlib

import cv2
import numpy as np
import pytest

from schemas.config import FovConfig
from schemas.shard import MASK_MEASURED
from stages.fov.crop import crop_K, fov_crop_window
from stages.fov.transform import fov_transform, render_view
from stages.fov.views import T_camview_cam, T_world_view, bounded_scan, ego_points
from tests.fov.view_scene import H, K, W, camera_T_cam_lidar, street_scan

CFG = FovConfig(out_width=160, out_height=40)


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


def _views(points, yaws):
    T = camera_T_cam_lidar()
    window = fov_crop_window(K, W, H, T, CFG.lidar_max_elevation_deg)
    K_out = crop_K(K, window, W, CFG.out_width, CFG.out_height)
    scan = bounded_scan(points, CFG)
    return {y: render_view(scan, K_out, T, CFG.out_width, CFG.out_height, CFG, yaw_deg=y) for y in yaws}


def test_view_0_is_the_real_depth_image_of_the_scene_without_the_ego_vehicle():
    scene, ego = street_scan()
    assert ego_points(ego, CFG.ego_box_m).all() and not ego_points(scene, CFG.ego_box_m).any()
    rgb = np.zeros((H, W, 3), np.uint8)
    with_ego = fov_transform(rgb, np.concatenate([scene, ego]), K, camera_T_cam_lidar(), CFG)
    # Digests of the depth and mask that the FoV transform made before virtual views existed (same scene,
    # ego points left out by hand): the refactor changed no pixel.
    assert (_digest(with_ego.depth_m), _digest(with_ego.mask)) == ("b4b5c5811531121c", "f654392ba4da1beb")
    depth0, mask0, _ = _views(np.concatenate([scene, ego]), [0.0])[0.0]
    np.testing.assert_array_equal(depth0, with_ego.depth_m)
    np.testing.assert_array_equal(mask0, with_ego.mask)
    # Without the ego box, the bonnet would fill 352 pixels of the real view.
    kept = fov_transform(rgb, np.concatenate([scene, ego]), K, camera_T_cam_lidar(), FovConfig(
        out_width=160, out_height=40, ego_box_m=(50.0, 51.0, 0.0, 1.0, 0.0, 1.0)))
    assert (kept.depth_m != with_ego.depth_m).sum() > 300


def test_yawed_views_look_at_the_walls_on_each_side():
    scene, ego = street_scan()
    views = _views(np.concatenate([scene, ego]), [0.0, 90.0, 180.0, 270.0])
    # The centre column at the horizon row band: wall ahead 25 m, behind 12 m, left 6 m, right 9 m.
    T = camera_T_cam_lidar()
    window = fov_crop_window(K, W, H, T, CFG.lidar_max_elevation_deg)
    K_out = crop_K(K, window, W, CFG.out_width, CFG.out_height)
    row, col = int(K_out[1, 2]) - 2, int(K_out[0, 2])
    want = {0.0: 25.0, 90.0: 6.0, 180.0: 12.0, 270.0: 9.0}
    for yaw, (depth, mask, _) in views.items():
        patch = depth[row - 1 : row + 2, col - 2 : col + 3]
        assert np.all(np.abs(patch - want[yaw]) < 0.35), (yaw, patch)
        assert (mask == MASK_MEASURED).mean() > 0.1
    # Looking back, the car's own roof would be the nearest thing in the image: it is not there.
    assert views[180.0][0][views[180.0][1] > 0].min() > 2.5


def test_view_pose_turns_left_for_positive_yaw():
    T_cam_lidar = camera_T_cam_lidar()
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = np.linalg.inv(T_cam_lidar[:3, :3])  # world = LiDAR axes: x forward, y left, z up
    T_world_cam[:3, 3] = [10.0, 5.0, 1.5]
    for yaw, forward in ((0.0, [1, 0, 0]), (90.0, [0, 1, 0]), (180.0, [-1, 0, 0]), (270.0, [0, -1, 0]), (-90.0, [0, -1, 0])):
        T = T_world_view(T_world_cam, T_cam_lidar, yaw)
        np.testing.assert_allclose(T[:3, 2], forward, atol=1e-12)  # optical axis
        np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # image down stays down
        np.testing.assert_array_equal(T[:3, 3], T_world_cam[:3, 3])  # same optical centre
    assert np.array_equal(T_camview_cam(T_cam_lidar, 0.0), np.eye(4))
    assert np.array_equal(T_camview_cam(T_cam_lidar, 360.0), np.eye(4))


def test_kitti_view_0_reproduces_the_real_depth_image(kitti_drive):
    from tests.kitti_calib import kitti_cam2

    K_k, T = kitti_cam2(kitti_drive.parent)
    rgb = cv2.cvtColor(cv2.imread(str(kitti_drive / "image_02" / "data" / "0000000000.png")), cv2.COLOR_BGR2RGB)
    pts = np.fromfile(kitti_drive / "velodyne_points" / "data" / "0000000000.bin", np.float32).reshape(-1, 4)[:, :3]
    r = fov_transform(rgb, pts, K_k, T, FovConfig())
    # Digests of the FoV transform before virtual views (KITTI's roof LiDAR puts no point in the ego box
    # that the front camera sees).
    assert (_digest(r.depth_m), _digest(r.mask)) == ("b6e6ec5710c82f7f", "840cf42bf35974e0")
    assert len(r.scan_xyz) > 100_000 and np.linalg.norm(r.scan_xyz, axis=1).max() <= 80.0


def test_ego_box_must_be_six_ordered_bounds():
    from pipeline.config import build_config
    from schemas.errors import ConfigError

    with pytest.raises(ConfigError, match=r"fov.ego_box_m: expected \[x_min, x_max, y_min, y_max, z_min, z_max\] with each min < max, got \[1.0, 0.0"):
        build_config("paper", overrides=["fov.ego_box_m=[1, 0, -1, 1, -2, 0]"])
    assert build_config("paper", overrides=["fov.ego_box_m=[-4, 1, -1, 1, -2, 0.5]"]).fov.ego_box_m == (-4.0, 1.0, -1.0, 1.0, -2.0, 0.5)
