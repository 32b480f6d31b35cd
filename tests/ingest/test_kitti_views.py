"""Virtual views on the real KITTI raw drive 0013 (skips where ../shared is absent): the 180 deg view of a
keyframe against a projection of the same raw Velodyne scan written here from the calibration files."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from pipeline.config import build_config
from schemas.shard import MASK_MEASURED
from stages.fov.transform import render_view
from stages.index.build import build_map, open_shard_set
from stages.ingest.run import ingest_log
from stages.shards.reader import iter_records, list_parts
from tests.index.map_fixtures import tiny_model
from tests.kitti_calib import kitti_cam2, top_by_sweep

OUT_W, OUT_H = 800, 128


def _raw_scan(drive: Path, frame: int) -> np.ndarray:
    """The Velodyne points of the log's ``frame``-th scan (this copy keeps every second KITTI frame)."""
    path = sorted((drive / "velodyne_points" / "data").glob("*.bin"))[frame]
    return np.fromfile(path, np.float32).reshape(-1, 4)[:, :3]


def _reference_views(drive: Path, frame: int, yaw_deg: float, ego_box_m, max_range_m: float = 80.0) -> np.ndarray:
    """Sparse range image (OUT_H, OUT_W) of camera 2 turned by ``yaw_deg`` about the Velodyne's z axis.

    Calibration as the KITTI devkit states it: x_cam2 = P_rect_02 R_rect_00 T_velo_to_cam x_velo. The crop
    keeps the rows below the +5 deg cone of Velodyne directions and is resized to 800 x 128. The yawed
    camera is the real one after rotating the scene by -yaw about the vertical line through its centre.
    """
    K, T_cam_velo = kitti_cam2(drive.parent)
    R, t = T_cam_velo[:3, :3], T_cam_velo[:3, 3]
    # Crop top: lowest image row any +5 deg Velodyne direction reaches (a dense sweep of azimuths).
    top = top_by_sweep(K, 1242, T_cam_velo, 5.0)
    sx, sy = OUT_W / 1242.0, OUT_H / (375.0 - top)
    scan = _raw_scan(drive, frame)
    p = scan.astype(np.float64)
    x0, x1, y0, y1, z0, z1 = ego_box_m
    ego = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1) & (p[:, 2] >= z0) & (p[:, 2] <= z1)
    rng = np.linalg.norm(p, axis=1)
    p, rng = p[~ego & (rng <= max_range_m)], rng[~ego & (rng <= max_range_m)]
    centre = -R.T @ t  # camera centre in the Velodyne frame
    a = math.radians(-yaw_deg)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    cam = (R @ (Rz @ (p - centre).T + centre[:, None])).T + t
    z = cam[:, 2]
    front = z > 1e-3
    u = (K[0, 0] * cam[front, 0] / z[front] + K[0, 2]) * sx
    v = (K[1, 1] * cam[front, 1] / z[front] + K[1, 2] - top) * sy
    inside = (u >= 0) & (u < OUT_W) & (v >= 0) & (v < OUT_H)
    image = np.full(OUT_H * OUT_W, np.inf)
    np.minimum.at(image, np.floor(v[inside]).astype(int) * OUT_W + np.floor(u[inside]).astype(int), rng[front][inside])
    image[np.isinf(image)] = 0.0
    return image.reshape(OUT_H, OUT_W)


def _agreement(ours_depth, ours_mask, ref):
    ours = ours_mask == MASK_MEASURED
    theirs = ref > 0
    same_set = (ours & theirs).sum() / max((ours | theirs).sum(), 1)
    both = ours & theirs
    return same_set, np.abs(ours_depth[both] - ref[both])


def test_kitti_180_view_equals_an_independent_projection(kitti_drive, tmp_path):
    cfg = build_config("paper")
    res = ingest_log(kitti_drive, tmp_path / "shards" / "k", cfg, "k")
    recs = list(iter_records(list_parts(res.shard_dir)))
    checked = 0
    for rec in recs[::9]:  # keyframes 0, 9, 18 (frames 0, 23, 48)
        ref_back = _reference_views(kitti_drive, rec.frame_index, 180.0, cfg.fov.ego_box_m)
        assert (ref_back > 0).mean() > 0.10  # the Velodyne sees behind the car: a real image to compare
        # Rendering the raw scan: the same pixels and ranges as the reference.
        raw = _raw_scan(kitti_drive, rec.frame_index)
        from stages.fov.views import bounded_scan

        depth, mask, _ = render_view(bounded_scan(raw, cfg.fov), rec.K, rec.T_cam_lidar, OUT_W, OUT_H, cfg.fov, yaw_deg=180.0)
        same, err = _agreement(depth, mask, ref_back)
        assert same > 0.999 and np.percentile(err, 99.9) < 1e-3
        # From the shard's stored scan (uint16 polar steps): a point moves <= 0.03 px, so a few pixels near a
        # border change owner (measured 96.6-96.8 % the same pixels, 0.3 mm median range difference).
        depth, mask, _ = render_view(rec.scan_xyz, rec.K, rec.T_cam_lidar, OUT_W, OUT_H, cfg.fov, yaw_deg=180.0)
        same, err = _agreement(depth, mask, ref_back)
        assert same > 0.95 and np.median(err) < 0.002 and np.mean(err < 0.05) > 0.98
        # The real view from the stored scan matches the stored depth image the same way.
        depth0, mask0, _ = render_view(rec.scan_xyz, rec.K, rec.T_cam_lidar, OUT_W, OUT_H, cfg.fov, yaw_deg=0.0)
        same0, _ = _agreement(depth0, mask0, np.where(rec.mask == MASK_MEASURED, rec.depth_m, 0))
        assert same0 > 0.95
        checked += 1
    assert checked == 3

    # A two-view map of the drive: 2 rows per keyframe, the 180 deg row looks the other way from the same place.
    model = tiny_model(tmp_path / "m.pt")
    from stages.encoder.api import load_encoder

    out = build_map([open_shard_set("k", res.shard_dir)], load_encoder(model), tmp_path / "maps" / "kv", map_name="kv",
                    model_name="m", view_yaws_deg=(0.0, 180.0))
    version = tmp_path / "maps" / "kv" / out.version
    from stages.index.layout import read_rows
    from stages.index.store import read_manifest

    table = read_rows(version, read_manifest(version)).to_pydict()
    manifest = json.loads((version / "manifest.json").read_text())
    assert len(table["keyframe_id"]) == 2 * len(recs) and manifest["keyframe_count"] == 2 * len(recs)
    assert table["view_yaw_deg"][:4] == [0.0, 180.0, 0.0, 180.0]
    T = np.asarray(table["T_world_cam"]).reshape(-1, 4, 4)
    np.testing.assert_allclose(T[0::2, :3, 3], T[1::2, :3, 3])
    assert np.all(np.einsum("ni,ni->n", T[0::2, :3, 2], T[1::2, :3, 2]) < -0.99)  # opposite optical axes
    assert manifest["view_yaws_deg"] == [0.0, 180.0]
    empty = manifest["view_empty_fraction"]["k"]
    assert set(empty) == {"0", "180"} and abs(empty["180"] - empty["0"]) < 0.3 and out.warnings == []
