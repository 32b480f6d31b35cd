"""Ingest of the real KITTI raw drive 0013 (skips where ../shared is absent), checked against keyframes
and depths derived here independently from the raw OXTS, calibration and Velodyne files."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.config import build_config
from schemas.shard import MASK_MEASURED
from stages.ingest.run import ingest_log
from stages.shards.reader import iter_records, list_parts
from tests.kitti_calib import read_calib

EARTH_RADIUS_M = 6378137.0


def _rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = t
    return T


def _stamps_ns(path: Path) -> np.ndarray:
    from datetime import datetime, timezone

    out = []
    for line in path.read_text().split("\n"):
        if line.strip():
            day, frac = line.strip().split(".")
            base = datetime.strptime(day, "%Y-%m-%d %H:%M:%S").replace(tzinfo=timezone.utc)
            out.append(int(base.timestamp()) * 10**9 + int(frac.ljust(9, "0")[:9]))
    return np.array(out, dtype=np.int64)


def independent_camera_positions(drive: Path) -> np.ndarray:
    """Camera-2 centres in the KITTI devkit's Mercator world, at the camera stamps."""
    root = drive.parent
    oxts = np.array([np.loadtxt(f)[:6] for f in sorted((drive / "oxts" / "data").glob("*.txt"))])
    lat, lon, alt, roll, pitch, yaw = oxts.T
    scale = np.cos(np.deg2rad(lat[0]))
    xyz = np.stack([scale * np.deg2rad(lon) * EARTH_RADIUS_M,
                    scale * EARTH_RADIUS_M * np.log(np.tan(np.deg2rad(90 + lat) / 2)), alt], axis=1)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
    imu2velo = read_calib(root / "calib_imu_to_velo.txt")
    velo2cam = read_calib(root / "calib_velo_to_cam.txt")
    c2c = read_calib(root / "calib_cam_to_cam.txt")
    T_velo_imu = _rt(imu2velo["R"], imu2velo["T"])
    T_cam0_velo = _rt(velo2cam["R"], velo2cam["T"])
    R_rect = _rt(c2c["R_rect_00"], np.zeros(3))
    P2 = c2c["P_rect_02"].reshape(3, 4)
    T_cam2_rect0 = _rt(np.eye(3), np.linalg.solve(P2[:, :3], P2[:, 3]))
    T_cam2_imu = T_cam2_rect0 @ R_rect @ T_cam0_velo @ T_velo_imu
    cam_in_imu = np.linalg.inv(T_cam2_imu)[:, 3]
    centres = np.einsum("nij,j->ni", R, cam_in_imu[:3]) + xyz
    # OXTS and camera stamps differ by a few ms: interpolate the centres at the camera stamps.
    t_oxts = _stamps_ns(drive / "oxts" / "timestamps.txt")
    t_cam = _stamps_ns(drive / "image_02" / "timestamps.txt")
    return np.stack([np.interp(t_cam, t_oxts, centres[:, i]) for i in range(3)], axis=1)


def expected_keyframes(centres: np.ndarray, spacing_m: float) -> list[int]:
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    travelled = np.concatenate([[0.0], np.cumsum(steps)])
    keep, last = [0], 0.0
    for i, d in enumerate(travelled):
        if d - last >= spacing_m:
            keep.append(i)
            last = d
    return keep


def test_real_kitti_keyframes_and_depths(kitti_drive, tmp_path):
    cfg = build_config("paper")
    res = ingest_log(kitti_drive, tmp_path / "shards" / "k", cfg, "k")
    recs = list(iter_records(list_parts(res.shard_dir)))
    centres = independent_camera_positions(kitti_drive)
    expected = expected_keyframes(centres, 5.0)
    got = [r.frame_index for r in recs]
    assert got == expected
    assert len(got) == 27  # 72 frames at ~5 Hz over ~171 m
    travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    assert res.manifest["drive_length_m"] == pytest.approx(travelled[-1], abs=0.05)
    # Keyframe camera centres agree with the independent chain within 5 cm, up to the choice of world
    # frame (the reader anchors it at the first pose): compare all pairwise distances.
    ours = np.array([r.T_world_cam[:3, 3] for r in recs])
    theirs = centres[expected]
    d_ours = np.linalg.norm(ours[:, None] - ours[None], axis=2)
    d_theirs = np.linalg.norm(theirs[:, None] - theirs[None], axis=2)
    assert np.abs(d_ours - d_theirs).max() < 0.05
    # Depth: the crop cuts rows above +5 deg elevation: row = cy - fy tan(5 deg) for a level LiDAR.
    r = recs[0]
    assert r.crop_top == pytest.approx(172.85 - 721.54 * np.tan(np.deg2rad(5.0)), abs=12) and r.crop_bottom == 375
    assert r.rgb.shape == (128, 800, 3) and r.depth_m.shape == (128, 800)
    measured = r.depth_m[r.mask == MASK_MEASURED]
    assert 0.10 < measured.size / r.depth_m.size < 0.30
    assert 5.0 < float(np.median(measured)) < 30.0
    assert measured.min() > 1.0 and r.depth_m.max() <= 80.0
    # Each measured pixel is the range of a real point of that scan (the nearest of those in its cell).
    scan = np.fromfile(kitti_drive / "velodyne_points" / "data" / "0000000000.bin", np.float32).reshape(-1, 4)
    ranges = np.sort(np.linalg.norm(scan[:, :3].astype(np.float64), axis=1))
    sample = measured[:: max(1, measured.size // 500)]
    pos = np.clip(np.searchsorted(ranges, sample), 1, len(ranges) - 1)
    nearest = np.minimum(np.abs(ranges[pos] - sample), np.abs(ranges[pos - 1] - sample))
    assert np.all(nearest <= 0.0011)
