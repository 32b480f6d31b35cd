"""Keyframe access for training: light metadata up front, pixels streamed from Parquet on demand.

Only the light columns (ids, poses) of every shard part are read at start. Pixels are decoded per row
group when first needed, resized to the model input and kept in a bounded LRU (``cache_rows`` rows), so
memory stays bounded whatever the dataset size.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow.parquet as pq

from schemas.config import ModelConfig
from schemas.errors import InputError
from stages.encoder.preprocess import resize_depth_min, resize_rgb
from stages.shards.reader import decode_cell, open_part, read_row_group

PIXEL_COLUMNS = ["rgb_png", "depth_png", "depth_scale_m", "cloud_xyz_f32", "T_cam_lidar", "K", "width", "height"]


@dataclass
class Keyframe:
    """One keyframe at model input size (what training needs)."""

    rgb: np.ndarray  # (h, w, 3) uint8
    depth_m: np.ndarray  # (h, w) float32, 0 = empty
    cloud_xyz: np.ndarray  # (N, 3) float32, LiDAR frame
    T_cam_lidar: np.ndarray  # (4, 4)
    K: np.ndarray  # (3, 3) scaled to the model input size
    scale: float  # model input width / shard image width


class KeyframeStore:
    """Indexable view of the keyframes of some shard parts, with a bounded LRU of decoded rows."""

    def __init__(self, parts: Sequence[Path], cfg: ModelConfig, cache_rows: int = 2048):
        self.cfg = cfg
        self.cache_rows = max(int(cache_rows), 1)
        self._files: dict[Path, pq.ParquetFile] = {}
        self._rows: list[tuple[Path, int, int]] = []  # (part, row group, row within group)
        drive_ids, kf_index, positions, views = [], [], [], []
        for path in parts:
            pf = open_part(Path(path))
            self._files[Path(path)] = pf
            for g in range(pf.num_row_groups):
                meta = read_row_group(pf, Path(path), g, ["drive_id", "keyframe_index", "T_world_cam"]).to_pydict()
                for r, (d, k, T) in enumerate(zip(meta["drive_id"], meta["keyframe_index"], meta["T_world_cam"])):
                    self._rows.append((Path(path), g, r))
                    drive_ids.append(d)
                    kf_index.append(k)
                    T = np.asarray(T, np.float64).reshape(4, 4)
                    positions.append(T[:3, 3])
                    views.append(T[:3, 2])  # optical axis (camera z) in the world frame
        if not self._rows:
            raise InputError("the shards hold no keyframes; ingest longer drives (a keyframe every 5 m)")
        self.drive_ids = np.asarray(drive_ids)
        self.keyframe_index = np.asarray(kf_index, np.int64)
        self.positions_m = np.asarray(positions, np.float64)  # camera centres, world frame
        self.view_dirs = np.asarray(views, np.float64)  # unit viewing directions, world frame
        self._lru: OrderedDict[int, Keyframe] = OrderedDict()
        self.decoded_groups = 0  # how many row groups were read (for tests of the bound)

    def __len__(self) -> int:
        return len(self._rows)

    def _load_group(self, path: Path, group: int, want: int) -> None:
        table = read_row_group(self._files[path], path, group, PIXEL_COLUMNS).to_pydict()
        self.decoded_groups += 1
        first = want - self._rows[want][2]  # global index of row 0 of this group
        w, h = self.cfg.input_width, self.cfg.input_height
        for r in range(len(table["rgb_png"])):
            idx = first + r
            if idx in self._lru:
                continue
            rgb = resize_rgb(decode_cell(table["rgb_png"][r], path, "rgb_png", group, color=True), w, h)
            depth = decode_cell(table["depth_png"][r], path, "depth_png", group).astype(np.float32) * float(table["depth_scale_m"][r])
            scale_x = w / float(table["width"][r])
            scale_y = h / float(table["height"][r])
            K = np.asarray(table["K"][r], np.float64).reshape(3, 3).copy()
            K[0] *= scale_x
            K[1] *= scale_y
            self._lru[idx] = Keyframe(
                rgb=rgb,
                depth_m=resize_depth_min(depth, w, h),
                cloud_xyz=np.frombuffer(table["cloud_xyz_f32"][r], dtype="<f4").reshape(-1, 3),
                T_cam_lidar=np.asarray(table["T_cam_lidar"][r], np.float64).reshape(4, 4),
                K=K,
                scale=scale_x,
            )
        self._lru.move_to_end(want)  # the row asked for survives the eviction below
        while len(self._lru) > self.cache_rows:
            self._lru.popitem(last=False)

    def get(self, idx: int) -> Keyframe:
        """Keyframe ``idx`` (decoding its row group on a cache miss)."""
        idx = int(idx)
        kf = self._lru.get(idx)
        if kf is None:
            path, group, _ = self._rows[idx]
            self._load_group(path, group, idx)
            kf = self._lru[idx]
        self._lru.move_to_end(idx)
        return kf
