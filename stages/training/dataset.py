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

from schemas.config import FovConfig, ModelConfig
from schemas.errors import InputError
from stages.encoder.preprocess import resize_depth_min, resize_rgb
from stages.fov.transform import cloud_in_view, render_view
from stages.shards.codec import decode_scan
from stages.shards.reader import decode_cell, open_part, read_row_group

PIXEL_COLUMNS = ["rgb_png", "depth_png", "depth_scale_m", "scan_u16", "scan_range_unit_m", "T_cam_lidar", "K", "width", "height"]
SCAN_COLUMNS = ("scan_u16", "scan_range_unit_m")


@dataclass
class Keyframe:
    """One keyframe at model input size (what training needs)."""

    rgb: np.ndarray  # (h, w, 3) uint8
    depth_m: np.ndarray  # (h, w) float32, 0 = empty
    cloud_xyz: np.ndarray  # (N, 3) float32, LiDAR frame: the stored scan's points in the camera's cropped image
    # (empty when the store was opened with need_cloud=False)
    T_cam_lidar: np.ndarray  # (4, 4)
    K: np.ndarray  # (3, 3) scaled to the model input size
    scale: float  # model input width / shard image width
    # depth images at the model input size of the store's view yaws after the first (the real view)
    view_depth_m: tuple[np.ndarray, ...] = ()


def _scan_views(table: dict, r: int, K_shard: np.ndarray, yaws_deg: tuple[float, ...], fov: FovConfig | None,
                size: tuple[int, int]) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """The stored scan's points in the shard image's frustum (what augmentation re-projects) and the
    depth images of the virtual views ``yaws_deg`` (rendered at the shard's resolution, then resized)."""
    scan = decode_scan(table["scan_u16"][r], float(table["scan_range_unit_m"][r]))
    T_cam_lidar = np.asarray(table["T_cam_lidar"][r], np.float64).reshape(4, 4)
    w, h = int(table["width"][r]), int(table["height"][r])
    # Range bound: the stored scan is already within the ingest's max depth.
    cloud = cloud_in_view(scan, K_shard, T_cam_lidar, w, h, None)  # the stored scan, at any range
    views = tuple(resize_depth_min(render_view(scan, K_shard, T_cam_lidar, w, h, fov, yaw_deg=y)[0], *size)
                  for y in yaws_deg)
    return cloud, views


class KeyframeStore:
    """Indexable view of the keyframes of some shard parts, with a bounded LRU of decoded rows."""

    def __init__(self, parts: Sequence[Path], cfg: ModelConfig, cache_rows: int = 2048,
                 view_yaws_deg: tuple[float, ...] = (0.0,), fov: FovConfig | None = None, need_cloud: bool = True):
        self.cfg = cfg
        # The stored scan is decoded only for what uses it (depth augmentation's cloud, virtual views):
        # ~14 ms a row, most of a small run's data loading otherwise.
        self.need_cloud = bool(need_cloud)
        self.view_yaws_deg = tuple(view_yaws_deg)  # the first is the real view (0)
        self.fov = fov or FovConfig()
        self.cache_rows = max(int(cache_rows), 1)
        self._files: dict[Path, pq.ParquetFile] = {}
        self._rows: list[tuple[Path, int, int]] = []  # (part, row group, row within group)
        drive_ids, kf_index, positions, views, poses, extrinsics = [], [], [], [], [], []
        for path in parts:
            pf = open_part(Path(path))
            self._files[Path(path)] = pf
            for g in range(pf.num_row_groups):
                meta = read_row_group(pf, Path(path), g, ["drive_id", "keyframe_index", "T_world_cam", "T_cam_lidar"]).to_pydict()
                for r, (d, k, T, Tc) in enumerate(zip(meta["drive_id"], meta["keyframe_index"], meta["T_world_cam"], meta["T_cam_lidar"])):
                    self._rows.append((Path(path), g, r))
                    drive_ids.append(d)
                    kf_index.append(k)
                    T = np.asarray(T, np.float64).reshape(4, 4)
                    positions.append(T[:3, 3])
                    views.append(T[:3, 2])  # optical axis (camera z) in the world frame
                    poses.append(T)
                    extrinsics.append(np.asarray(Tc, np.float64).reshape(4, 4))
        if not self._rows:
            raise InputError("the shards hold no keyframes; ingest longer drives (a keyframe every 5 m)")
        self.drive_ids = np.asarray(drive_ids)
        self.keyframe_index = np.asarray(kf_index, np.int64)
        self.positions_m = np.asarray(positions, np.float64)  # camera centres, world frame
        self.view_dirs = np.asarray(views, np.float64)  # unit viewing directions, world frame
        self.T_world_cam = np.asarray(poses, np.float64)  # (N, 4, 4)
        self.T_cam_lidar = np.asarray(extrinsics, np.float64)  # (N, 4, 4)
        self._lru: OrderedDict[int, Keyframe] = OrderedDict()
        self.decoded_groups = 0  # how many row groups were read (for tests of the bound)

    def __len__(self) -> int:
        return len(self._rows)

    def _load_group(self, path: Path, group: int, want: int) -> None:
        use_scan = self.need_cloud or len(self.view_yaws_deg) > 1
        columns = PIXEL_COLUMNS if use_scan else [c for c in PIXEL_COLUMNS if c not in SCAN_COLUMNS]
        table = read_row_group(self._files[path], path, group, columns).to_pydict()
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
            K_shard = np.asarray(table["K"][r], np.float64).reshape(3, 3)
            if use_scan:
                cloud, view_depth = _scan_views(table, r, K_shard, self.view_yaws_deg[1:], self.fov, (w, h))
            else:
                cloud, view_depth = np.zeros((0, 3), np.float32), ()
            K = K_shard.copy()
            K[0] *= scale_x
            K[1] *= scale_y
            self._lru[idx] = Keyframe(
                rgb=rgb,
                depth_m=resize_depth_min(depth, w, h),
                cloud_xyz=cloud,
                T_cam_lidar=np.asarray(table["T_cam_lidar"][r], np.float64).reshape(4, 4),
                K=K,
                scale=scale_x,
                view_depth_m=view_depth,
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
