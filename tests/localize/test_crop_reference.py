"""localize cuts the camera image where ingest cut it, also when the query log is read without LiDAR.

The simulator's camera is pitched down 1 deg on a level LiDAR (KITTI-like): assuming a LiDAR level with
the camera would move the crop by ~7 rows and halve recall (measured on the demo: 0.33 -> 0.17)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from schemas.config import SourceConfig
from stages.fov.crop import fov_crop_window
from stages.localize.run import crop_reference
from stages.sources.open import open_log


def _indexes(log):
    """(camera-only, with-LiDAR) indexes of one log."""
    reader = open_log(log)
    try:
        return reader.index(SourceConfig(), need_lidar=False), reader.index(SourceConfig(), need_lidar=True)
    finally:
        reader.close()


def test_body_frame_stands_in_for_a_missing_lidar():
    T_body_cam = np.eye(4)
    T_body_cam[:3, 3] = [1.0, 0.0, 1.6]
    assert crop_reference(SimpleNamespace(T_cam_lidar=None, T_body_cam=None)) is None
    np.testing.assert_allclose(crop_reference(SimpleNamespace(T_cam_lidar=None, T_body_cam=T_body_cam)), np.linalg.inv(T_body_cam))
    lidar = np.eye(4)
    assert crop_reference(SimpleNamespace(T_cam_lidar=lidar, T_body_cam=T_body_cam)) is lidar


def test_camera_only_read_of_a_simulated_drive_gets_the_ingest_window(run_cli, tmp_path):
    log = tmp_path / "d1.mcap"
    code, _out, err = run_cli("simulate", "--drive", "1", "--seconds", "1.5", "--rate", "2", "--out", str(log))
    assert code == 0, err
    camera_only, with_lidar = _indexes(log)
    K = np.asarray(with_lidar.camera_calibration.K)
    ingest_window = fov_crop_window(K, 621, 188, with_lidar.T_cam_lidar, 5.0)
    assert ingest_window == (56, 188)  # +5 deg above a level LiDAR, camera pitched 1 deg down, fy = 360 px
    assert camera_only.T_cam_lidar is None
    assert fov_crop_window(K, 621, 188, crop_reference(camera_only), 5.0) == ingest_window
    assert fov_crop_window(K, 621, 188, None, 5.0) == (63, 188)  # the old assumption: 7 rows off


def test_kitti_camera_only_read_gets_the_ingest_window(kitti_drive):
    camera_only, with_lidar = _indexes(kitti_drive)
    K = np.asarray(camera_only.camera_calibration.K)
    got = fov_crop_window(K, 1242, 375, crop_reference(camera_only), 5.0)
    # the calibration's Velodyne -> cam2 even without reading a scan: rows [118, 375) as ingest cut them
    assert got == fov_crop_window(K, 1242, 375, with_lidar.T_cam_lidar, 5.0) == (118, 375)
