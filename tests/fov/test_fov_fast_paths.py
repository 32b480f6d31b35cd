"""The per-column / np.compress fast paths of ingest give exactly what the row-wise reference formulas give.

Each reference below is the straightforward numpy formula (an (N, 3) float64 array, reductions over axis 1,
boolean indexing); the product computes the same numbers one float64 column at a time. Inputs include
NaN and infinite points, points on the range bound and inside the ego box, and float64 clouds.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from schemas.config import FovConfig
from schemas.shard import scan_unit_for
from stages.fov.crop import crop_K, fov_crop_window
from stages.fov.project import MIN_CAM_Z_M, check_calibration, project_lidar
from stages.fov.transform import fov_transform
from stages.fov.views import bounded_scan, ego_points
from stages.shards.codec import decode_png, decode_scan, encode_png, encode_scan
from stages.sources.decode import decode_pointcloud2
from tests.fov.view_scene import H, K, W, camera_T_cam_lidar, street_scan

CFG = FovConfig(out_width=160, out_height=40)


def _cloud(seed: int, n: int = 40_000, dtype=np.float32) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = rng.normal(0.0, 30.0, (n, 3))
    p[: n // 20] = rng.uniform(-3.0, 2.0, (n // 20, 3)) * [1.0, 0.5, 0.8]  # many inside the ego box
    bound = rng.normal(size=(200, 3))
    p[n // 20 : n // 20 + 200] = bound / np.linalg.norm(bound, axis=1, keepdims=True) * 80.0  # on the range bound
    bad = rng.choice(n, 300, replace=False)
    p[bad[:100], 0] = np.nan
    p[bad[100:200], 1] = np.inf
    p[bad[200:], 2] = -np.inf
    return p.astype(dtype)


def _bounded_reference(points: np.ndarray, cfg: FovConfig) -> np.ndarray:
    p = np.asarray(points)[:, :3]
    with np.errstate(invalid="ignore"):
        p64 = p.astype(np.float64)
        keep = np.isfinite(p64).all(axis=1) & (np.sqrt((p64 * p64).sum(axis=1)) <= cfg.max_depth_m)
    keep[keep] = ~ego_points(p[keep], cfg.ego_box_m)
    return np.ascontiguousarray(p[keep], dtype=np.float32)


def _scan_reference(xyz: np.ndarray, unit: float) -> bytes:
    p = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    q_rng = np.rint(np.sqrt((p * p).sum(axis=1)) / unit)
    az = np.arctan2(p[:, 1], p[:, 0])
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    planes = np.stack([np.rint(az * (32768 / np.pi)).astype(np.int64) % 65536,
                       np.rint(el * (32767 / (np.pi / 2))).astype(np.int64) % 65536,
                       q_rng.astype(np.int64)]).astype(np.uint16)
    return np.diff(planes, axis=1, prepend=np.zeros((3, 1), np.uint16)).astype("<u2").tobytes()


def _project_reference(points: np.ndarray, K_, T, width: int, height: int, max_range_m: float):
    K_, T = check_calibration(K_, T)
    P = K_ @ T[:3, :]
    x, y, z = np.asarray(points)[:, :3].astype(np.float64).T.copy()
    row = lambda k, x, y, z: P[k, 0] * x + P[k, 1] * y + P[k, 2] * z + P[k, 3]  # noqa: E731
    with np.errstate(invalid="ignore"):
        front = np.flatnonzero(row(2, x, y, z) > MIN_CAM_Z_M)
    x, y, z = x[front], y[front], z[front]
    w = row(2, x, y, z)
    u, v = row(0, x, y, z) / w, row(1, x, y, z) / w
    rng = np.sqrt(x * x + y * y + z * z)
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (rng <= max_range_m)
    flat = np.full(height * width, np.inf, dtype=np.float32)
    np.minimum.at(flat, v[inside].astype(np.int64) * width + u[inside].astype(np.int64), rng[inside].astype(np.float32))
    flat[np.isinf(flat)] = 0.0
    in_image = np.zeros(len(points), dtype=bool)
    in_image[front[inside]] = True
    return flat.reshape(height, width), in_image


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_bounded_scan_matches_the_row_wise_reference(seed, dtype):
    cloud = _cloud(seed, dtype=dtype)
    got, want = bounded_scan(cloud, CFG), _bounded_reference(cloud, CFG)
    assert got.dtype == np.float32 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, want)
    # The case mix is what the test claims: some dropped for range, for the ego box and for NaN/inf.
    assert 1_000 < len(cloud) - len(want) < len(cloud) // 2
    # A (N, 4) cloud (x, y, z, intensity) gives the same points as its first three columns.
    wide = np.concatenate([cloud, np.ones((len(cloud), 1), dtype)], axis=1)
    np.testing.assert_array_equal(bounded_scan(wide, CFG), want)


def test_bounded_scan_with_an_unbounded_range_still_drops_non_finite_points():
    cloud = _cloud(3)
    cfg = FovConfig(out_width=160, out_height=40, max_depth_m=1e12)  # the config refuses inf: 1e12 m is as far
    got = bounded_scan(cloud, cfg)
    np.testing.assert_array_equal(got, _bounded_reference(cloud, cfg))
    assert np.isfinite(got).all() and len(got) > 0.9 * len(cloud)


@pytest.mark.parametrize("seed", [0, 1])
def test_scan_encoding_matches_the_row_wise_reference_byte_for_byte(seed):
    scan = bounded_scan(_cloud(seed), CFG)
    unit = scan_unit_for(CFG.max_depth_m)
    data = encode_scan(scan, unit)
    assert data == _scan_reference(scan, unit)
    assert encode_scan(scan.astype(np.float64), unit) == data  # any float dtype, same bytes
    assert encode_scan(np.zeros((0, 3), np.float32), unit) == b""
    # Round trip within the encoding's steps (range unit, angle steps at 80 m).
    back = decode_scan(data, unit)
    assert np.abs(np.linalg.norm(back, axis=1) - np.linalg.norm(scan, axis=1)).max() < unit
    assert np.abs(back - scan).max() < 0.01


@pytest.mark.parametrize("seed", [0, 1])
def test_projection_matches_the_reference_z_buffer(seed):
    T = camera_T_cam_lidar()
    window = fov_crop_window(K, W, H, T, CFG.lidar_max_elevation_deg)
    K_out = crop_K(K, window, W, CFG.out_width, CFG.out_height)
    scene, ego = street_scan()
    cloud = np.concatenate([scene, ego, _cloud(seed)]).astype(np.float32)
    got = project_lidar(cloud, K_out, T, CFG.out_width, CFG.out_height, max_range_m=CFG.max_depth_m)
    depth, in_image = _project_reference(cloud, K_out, T, CFG.out_width, CFG.out_height, CFG.max_depth_m)
    np.testing.assert_array_equal(got.depth_m, depth)
    np.testing.assert_array_equal(got.in_image, in_image)
    assert (depth > 0).sum() > 1_000  # the street fills a good part of the image


def _cloud_msg(xyz: np.ndarray, extra_fields: int = 1):
    """A PointCloud2-shaped message object over x, y, z float32 + padding fields (as rosbags returns it)."""
    from types import SimpleNamespace

    n = len(xyz)
    step = 4 * (3 + extra_fields)
    buf = np.zeros((n, 3 + extra_fields), np.float32)
    buf[:, :3] = xyz
    fields = [SimpleNamespace(name=c, offset=4 * i, datatype=7, count=1) for i, c in enumerate("xyz")]
    return SimpleNamespace(fields=fields, is_bigendian=False, point_step=step, row_step=step * n, height=1, width=n,
                           data=buf.view(np.uint8).reshape(-1))


def test_cloud_decoding_drops_exactly_the_non_finite_points():
    xyz = _cloud(4)
    got = decode_pointcloud2(_cloud_msg(xyz))
    np.testing.assert_array_equal(got, xyz[np.isfinite(xyz).all(axis=1)])
    assert len(got) == len(xyz) - 300
    finite = np.nan_to_num(xyz, posinf=1.0, neginf=-1.0)  # all finite: returned whole
    np.testing.assert_array_equal(decode_pointcloud2(_cloud_msg(finite)), finite)


def test_png_cells_decode_to_the_same_pixels_and_stay_small():
    rng = np.random.default_rng(5)
    scene, ego = street_scan()
    rgb = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (9, 9), 3.0)
    fov = fov_transform(rgb, np.concatenate([scene, ego]), K, camera_T_cam_lidar(), CFG)
    depth_u16 = np.rint(fov.depth_m / 0.002).astype(np.uint16)
    for image, color in ((fov.rgb, True), (depth_u16, False), (fov.mask, False)):
        cell = encode_png(image)
        back = decode_png(cell, color=color)
        assert back.dtype == image.dtype
        np.testing.assert_array_equal(back, image)
        assert len(cell) < image.nbytes + 4096  # stored (level 0): the Parquet column compresses the cell
