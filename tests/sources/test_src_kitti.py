"""The real KITTI raw drive 0013 (every second frame): counts, calibration chain, poses vs oxts velocities."""
from __future__ import annotations

import calendar
import numpy as np

from stages.sources.open import open_log
from tests.kitti_calib import read_calib


def test_kitti_frames_and_stamps(kitti_drive):
    log = open_log(kitti_drive)
    idx = log.index(None)
    assert idx.drive_id == "2011_09_26_drive_0013_sync"
    assert len(idx.camera) == len(idx.lidar) == 72 and idx.poses.stamps_ns.size == 72
    assert [r.handle[0] for r in idx.camera] == list(range(0, 144, 2))  # file numbers 0, 2, ..., 142
    first = calendar.timegm((2011, 9, 26, 13, 10, 51)) * 10**9 + 168593664
    assert idx.camera[0].stamp_ns == first
    gaps = np.diff([r.stamp_ns for r in idx.camera]) * 1e-9
    assert 0.19 < gaps.min() and gaps.max() < 0.23  # ~5 Hz after dropping odd frames
    # camera and scan of the same frame number are within 20 ms
    assert max(abs(c.stamp_ns - l.stamp_ns) for c, l in zip(idx.camera, idx.lidar)) < 20_000_000
    assert idx.skipped == {} and idx.warnings == []


def test_kitti_projection_matches_devkit_and_is_plausible(kitti_drive):
    log = open_log(kitti_drive)
    idx = log.index(None)
    calib_dir = kitti_drive.parent
    c2c, v2c = read_calib(calib_dir / "calib_cam_to_cam.txt"), read_calib(calib_dir / "calib_velo_to_cam.txt")
    P2 = c2c["P_rect_02"].reshape(3, 4)
    R0 = np.eye(4)
    R0[:3, :3] = c2c["R_rect_00"].reshape(3, 3)
    Tr = np.eye(4)
    Tr[:3, :3], Tr[:3, 3] = v2c["R"].reshape(3, 3), v2c["T"]
    _, xyz = next(log.read_clouds(idx.lidar[:1]))
    raw = np.fromfile(kitti_drive / "velodyne_points" / "data" / "0000000000.bin", np.float32).reshape(-1, 4)
    assert xyz.shape == (raw.shape[0], 3)
    X = np.c_[xyz.astype(np.float64), np.ones(len(xyz))]
    dev = (P2 @ R0 @ Tr @ X.T).T  # devkit projection, homogeneous pixels
    cam = (idx.T_cam_lidar @ X.T).T[:, :3]
    ours = (idx.camera_calibration.K @ cam.T).T
    front = cam[:, 2] > 1.0
    np.testing.assert_allclose(ours[front, :2] / ours[front, 2:], dev[front, :2] / dev[front, 2:], atol=1e-6)
    uv = ours[front, :2] / ours[front, 2:]
    W, H = idx.camera_calibration.width, idx.camera_calibration.height
    assert (W, H) == (1242, 375)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    assert inside.sum() > 15_000
    # the LiDAR sees ~2 deg up to ~25 deg down: most in-image points fall in the image's lower part
    assert (uv[inside, 1] > H / 3).mean() > 0.9
    rng = np.linalg.norm(xyz[front][inside], axis=1)
    assert 5.0 < np.median(rng) < 40.0
    # camera 2 sits ~6 cm left of camera 0 (t = K^-1 P_rect_02[:, 3]) and ~0.27 m behind the Velodyne
    assert abs(idx.T_cam_lidar[2, 3] + 0.2694) < 1e-3


def test_kitti_poses_match_oxts_velocities(kitti_drive):
    log = open_log(kitti_drive)
    idx = log.index(None)
    files = sorted((kitti_drive / "oxts" / "data").glob("*.txt"))
    ox = np.array([np.loadtxt(f) for f in files])
    t = idx.poses.stamps_ns * 1e-9
    speed = np.hypot(ox[:, 8], ox[:, 9])  # vf, vl
    integrated = float(np.sum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t)))
    travelled = float(np.linalg.norm(np.diff(idx.poses.T_world_body[:, :3, 3], axis=0), axis=1).sum())
    assert 160 < travelled < 180
    assert abs(travelled - integrated) / integrated < 0.03, (travelled, integrated)
    np.testing.assert_allclose(idx.poses.T_world_body[0], np.eye(4), atol=1e-9)
    # camera looks forward: its optical z axis is the IMU's x (forward) axis
    assert idx.T_body_cam[:3, 2] @ [1, 0, 0] > 0.99
