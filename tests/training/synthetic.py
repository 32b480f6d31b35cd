"""Synthetic keyframe shards for training tests: a street of facades seen by a side-looking camera.

Facade segments (2 m wide along the street) each have a distance from the road, a height and a colour.
A camera at along-street position s looks sideways; each pixel ray is cast against the facades and the
ground, so the RGB image and the depth image of one place share the same silhouettes (what the encoder
must learn to match across modalities), while places differ.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from schemas.shard import MASK_EMPTY, MASK_MEASURED, KeyframeRecord
from stages.shards.writer import write_records

SEG_M = 2.0
CAM_H_M = 1.6


def make_street(seed: int, length_m: float, colour_spread: float = 95.0) -> dict:
    """Random facades along [0, length_m]; ``colour_spread`` = how far facade colours vary around grey."""
    rng = np.random.default_rng(seed)
    n = int(length_m / SEG_M) + 20
    return {
        "start": np.arange(n) * SEG_M - 20.0,
        "dist": rng.uniform(6.0, 30.0, n),
        "height": rng.uniform(3.0, 18.0, n),
        "colour": 135 + rng.uniform(-colour_spread, colour_spread, (n, 3)),
    }


def render(street: dict, s_m: float, width: int, height: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb uint8, depth_m float32, K) of a side-looking camera at along-street position ``s_m``."""
    f = width / 2.0  # 90 deg horizontal FoV
    cx, cy = width / 2.0, height * 0.45
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    u = np.arange(width) + 0.5
    t = (u - cx) / f  # lateral slope of each column's ray
    s_hit = s_m + t[:, None] * street["dist"][None, :]  # (W, nseg) along-street hit position per facade
    hits = (s_hit >= street["start"][None]) & (s_hit < street["start"][None] + SEG_M)
    d = np.where(hits, street["dist"][None], np.inf)
    seg = np.argmin(d, axis=1)
    z_fac = d[np.arange(width), seg]  # (W,) depth of the facade seen by each column
    v = np.arange(height) + 0.5
    e = (cy - v) / f  # elevation slope of each row
    y_fac = CAM_H_M + e[:, None] * z_fac[None]  # height of the ray at the facade
    on_fac = (y_fac >= 0) & (y_fac <= street["height"][seg][None])
    z_ground = np.where(e < 0, CAM_H_M / np.maximum(-e, 1e-9), np.inf)[:, None] * np.ones((1, width))
    ground = (y_fac < 0) & (z_ground < 60)
    depth = np.where(on_fac, z_fac[None], np.where(ground, z_ground, 0.0)).astype(np.float32)
    col = street["colour"][seg]  # (W, 3)
    fog = np.exp(-z_fac / 12.0)[None, :, None]
    rgb = np.empty((height, width, 3), np.float32)
    rgb[:] = np.array([150, 190, 235], np.float32)  # sky
    fac_rgb = col[None] * fog + 120 * (1 - fog)
    rgb = np.where(on_fac[..., None], fac_rgb, rgb)
    rgb = np.where(ground[..., None], np.array([90, 90, 90], np.float32), rgb)
    rgb += rng.normal(0, 6, rgb.shape)
    return np.clip(rgb, 0, 255).astype(np.uint8), depth, K


def cloud_from_depth(depth: np.ndarray, K: np.ndarray, step: int = 2) -> np.ndarray:
    """Back-project valid depth pixels (every ``step``) into camera-frame points (the 'LiDAR' cloud)."""
    v, u = np.nonzero(depth[::step, ::step] > 0)
    v, u = v * step + 0.5, u * step + 0.5
    z = depth[v.astype(int), u.astype(int)]
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], 1).astype(np.float32)


def drive_records(street: dict, drive_id: str, offset_m: float, count: int, width: int, height: int, seed: int) -> list[KeyframeRecord]:
    """Keyframes every 5 m (starting at ``offset_m``) along the street."""
    rng = np.random.default_rng(seed)
    recs = []
    for k in range(count):
        s = offset_m + 5.0 * k
        rgb, depth, K = render(street, s, width, height, rng)
        T = np.eye(4)
        T[0, 3] = s
        recs.append(KeyframeRecord(
            drive_id=drive_id, keyframe_index=k, frame_index=10 * k, stamp_ns=k * 10**9, lidar_stamp_ns=k * 10**9,
            travelled_m=5.0 * k, T_world_cam=T, T_world_lidar=T, T_cam_lidar=np.eye(4), K=K,
            rgb=rgb, depth_m=depth, mask=np.where(depth > 0, MASK_MEASURED, MASK_EMPTY).astype(np.uint8),
            scan_xyz=cloud_from_depth(depth, K), crop_top=0, crop_bottom=height, source_width=width,
            source_height=height, K_source=K, world_frame="map", source="synthetic.mcap",
            camera_topic="/cam", lidar_topic="/lidar",
        ))
    return recs


def write_drives(root: Path, drives: dict[str, float], count: int, width: int = 160, height: int = 32,
                 street_seed: int = 3, colour_spread: float = 95.0) -> dict[str, list[Path]]:
    """Write one shard folder per drive (drive id -> along-street offset); returns the part paths."""
    street = make_street(street_seed, 5.0 * count + 10, colour_spread)
    out = {}
    for i, (drive, offset) in enumerate(drives.items()):
        folder = Path(root) / drive
        out[drive] = write_records(folder, drive_records(street, drive, offset, count, width, height, seed=100 + i))
        manifest = {"format": "modalink.shard_set", "version": "1.0", "drive_id": drive, "parts": manifest_parts(out[drive])}
        (folder / "manifest.json").write_text(json.dumps(manifest) + "\n")
    return out


def manifest_parts(paths: list[Path]) -> list[dict]:
    """The shard-set manifest's ``parts`` entries (name, rows, size, sha256) of written part files."""
    import hashlib

    import pyarrow.parquet as pq

    return [{"name": p.name, "rows": pq.read_metadata(p).num_rows, "size": p.stat().st_size,
             "sha256": hashlib.sha256(p.read_bytes()).hexdigest()} for p in paths]
