"""The FoV transform on the real KITTI raw drive 0013, frame 0 (calibration parsed independently of the product, tests/kitti_calib.py)."""

import cv2
import numpy as np

from schemas.config import FovConfig
from schemas.shard import MASK_EMPTY, MASK_INTERPOLATED, MASK_MEASURED
from stages.fov.transform import fov_transform
from tests.kitti_calib import kitti_cam2, top_by_sweep


def test_kitti_frame_0(kitti_drive):
    K, T = kitti_cam2(kitti_drive.parent)
    bgr = cv2.imread(str(kitti_drive / "image_02" / "data" / "0000000000.png"))
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    pts = np.fromfile(kitti_drive / "velodyne_points" / "data" / "0000000000.bin", np.float32).reshape(-1, 4)[:, :3]
    assert rgb.shape == (375, 1242, 3) and len(pts) == 115267
    r = fov_transform(rgb, pts, K, T, FovConfig())
    # The horizon of the 5 deg cone is lowest at column ~521, row 117.78 -> top row 118.
    assert top_by_sweep(K, 1242, T, 5.0) == 118
    assert (r.crop_top, r.crop_bottom) == (118, 375)
    assert r.rgb.shape == (128, 800, 3) and r.depth_m.shape == (128, 800)
    measured = r.mask == MASK_MEASURED
    valid = r.mask != MASK_EMPTY
    # Measured on this frame: 16.5 % measured, 65.7 % valid after completion, median 14.46 m.
    assert 0.14 < measured.mean() < 0.19
    assert 0.60 < valid.mean() < 0.72
    assert valid.mean() > 3 * measured.mean()  # completion fills most gaps between beams
    assert (r.mask == MASK_INTERPOLATED).sum() == valid.sum() - measured.sum()
    d = r.depth_m[valid]
    assert d.min() >= 1.0 and d.max() <= 80.0
    assert 13.0 < float(np.median(r.depth_m[measured])) < 16.0
    assert 15_000 < len(r.cloud_in_frustum) < 20_000
    # K after crop: fx scaled by 800/1242, cy shifted by 118 and scaled by 128/257.
    np.testing.assert_allclose(r.K[0, 0], K[0, 0] * 800 / 1242)
    np.testing.assert_allclose(r.K[1, 2], (K[1, 2] - 118) * 128 / 257)
