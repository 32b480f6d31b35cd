"""Tiny real inputs for map tests: shard sets written by the real shard sink, and an untrained tiny encoder
checkpoint (real network, real torch.save / weights_only load)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from schemas.shard import MASK_EMPTY, MASK_MEASURED, SHARD_SET_CONTRACT, KeyframeRecord
from schemas.versioning import seal
from stages.shards.writer import write_records

W, H = 320, 64  # the tiny preset's input size
K_TINY = np.array([[160.0, 0, 160.0], [0, 160.0, 32.0], [0, 0, 1.0]])


def place_depth(place: int, width: int = W, height: int = H) -> np.ndarray:
    """A deterministic depth image (m) of place ``place``: facade blocks of place-specific depths, sky empty."""
    rng = np.random.default_rng(1000 + place)
    cols = rng.uniform(4.0, 40.0, 10)
    tops = rng.integers(0, height // 2, 10)
    d = np.zeros((height, width), np.float32)
    for i in range(10):
        c0, c1 = i * width // 10, (i + 1) * width // 10
        d[tops[i]:, c0:c1] = cols[i]
    return d


def depth_as_rgb(depth_m: np.ndarray) -> np.ndarray:
    """An RGB image whose encoder input equals the depth image's (so an untrained encoder matches them).

    Inverts stages/encoder/preprocess: depth -> unit (near = 1) -> grey-normalised value x; the RGB
    pixel of channel c is 255 * (mean_c + std_c * x).
    """
    from stages.encoder.preprocess import GREY_MEAN, GREY_STD, IMAGENET_MEAN, IMAGENET_STD

    unit = np.where(depth_m > 0, 1.0 - np.clip(depth_m, 0, 80) / 80.0, 0.0)
    x = (unit - GREY_MEAN) / GREY_STD
    rgb = 255.0 * (IMAGENET_MEAN[None, None] + IMAGENET_STD[None, None] * x[..., None])
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def T_at(x_m: float, y_m: float = 0.0) -> np.ndarray:
    """T_world_cam of a camera at (x, y, 0) looking along +x (camera z forward)."""
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[0, 3], T[1, 3] = x_m, y_m
    return T


def write_drive(shards_dir: Path, drive: str, places: list[int], world_frame: str = "map", spacing_m: float = 5.0,
                fov: dict | None = None, shown: list[int] | None = None) -> Path:
    """One drive's shard folder: keyframe k shows ``place_depth(places[k])`` at x = places[k] * spacing
    (``shown``: the places the keyframes show instead, e.g. a street that repeats itself)."""
    folder = Path(shards_dir) / drive
    recs = []
    for k, p in enumerate(places):
        depth = place_depth(p if shown is None else shown[k])
        T = T_at(p * spacing_m)
        recs.append(KeyframeRecord(
            drive_id=drive, keyframe_index=k, frame_index=k, stamp_ns=(k + 1) * 10**9, lidar_stamp_ns=(k + 1) * 10**9,
            travelled_m=spacing_m * k, T_world_cam=T, T_world_lidar=T, T_cam_lidar=np.eye(4), K=K_TINY,
            rgb=depth_as_rgb(depth), depth_m=depth, mask=np.where(depth > 0, MASK_MEASURED, MASK_EMPTY).astype(np.uint8),
            scan_xyz=np.zeros((0, 3), np.float32), crop_top=0, crop_bottom=H, source_width=W, source_height=H,
            K_source=K_TINY, world_frame=world_frame, source=f"{drive}.mcap", camera_topic="/cam", lidar_topic="/lidar"))
    parts = write_records(folder, recs, rows_per_part=8)
    manifest = {"parts": manifest_parts(parts), "schema": SHARD_SET_CONTRACT.name, "schema_version": str(SHARD_SET_CONTRACT), "drive_id": drive,
                "config": {"fov": fov or {"out_width": W, "out_height": H}}, "world_frame": world_frame,
                "counts": {"keyframes": len(places)}}
    (folder / "manifest.json").write_text(json.dumps(seal(manifest), indent=2, sort_keys=True) + "\n")
    return folder


def tiny_model(path: Path, seed: int = 0) -> Path:
    """An untrained tiny-preset encoder checkpoint (deterministic weights from ``seed``)."""
    import torch

    from pipeline.config import preset
    from schemas.model import MODEL_CONTRACT
    from stages.encoder.api import save_checkpoint
    from stages.encoder.model import ModaLinkNet, config_to_dict

    torch.manual_seed(seed)
    cfg = preset("tiny").model
    net = ModaLinkNet(cfg).eval()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, {"format": MODEL_CONTRACT.name, "version": str(MODEL_CONTRACT), "model_config": config_to_dict(cfg),
                           "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()}})
    return path


def manifest_parts(paths: list[Path]) -> list[dict]:
    """The shard-set manifest's ``parts`` entries (name, rows, size, sha256) of written part files."""
    import hashlib

    import pyarrow.parquet as pq

    return [{"name": p.name, "rows": pq.read_metadata(p).num_rows, "size": p.stat().st_size,
             "sha256": hashlib.sha256(p.read_bytes()).hexdigest()} for p in paths]


def workspace_of_drives(root: Path, drives: dict[str, list[int]], model_seeds: tuple[int, ...] = (0,)) -> Path:
    """A workspace with one shard set per drive (its keyframes at ``places``) and untrained models m0, m1, ..."""
    for d, places in drives.items():
        write_drive(root / "shards", d, places)
    for n, seed in enumerate(model_seeds):
        tiny_model(root / "models" / f"m{n}" / "model.pt", seed=seed)
    return root
