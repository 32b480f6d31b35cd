"""Every configured view of every keyframe as a depth image, streamed in batches for build-map.

View 0 (the real camera) is the depth image ingest stored; any other yaw is rendered from the keyframe's
stored 360 deg scan by the FoV stage's :func:`~stages.fov.transform.render_view` with the shard's own
intrinsics, resolution and FoV config, so every view of a map is made like the real one. Rows come out
keyframe by keyframe, each keyframe's views in the configured order.
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import fields
from pathlib import Path
from typing import Any, Iterator, Protocol, Sequence

import numpy as np

from schemas.config import FovConfig
from schemas.errors import ConfigError, InputError
from stages.fov.transform import render_view
from stages.fov.views import T_world_view
from stages.index.view_jitter import USED_KEY, renders_used
from stages.shards.codec import decode_scan
from stages.shards.reader import decode_cell, iter_located_batches

_META = ["drive_id", "keyframe_index", "stamp_ns", "T_world_cam", "world_frame", "depth_png", "depth_scale_m"]
_RENDER = ["scan_u16", "scan_range_unit_m", "K", "T_cam_lidar", "width", "height"]


class _ShardSet(Protocol):
    drive: str
    parts: list[Path]  # the verified parts its manifest lists


def fov_config(values: dict[str, Any]) -> FovConfig:
    """The FovConfig a shard manifest recorded (keys it lacks keep their defaults; lists become tuples)."""
    known = {f.name for f in fields(FovConfig)}
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in (values or {}).items() if k in known}
    try:
        return FovConfig(**given)
    except (TypeError, ConfigError) as exc:
        raise InputError(f"the shards' recorded FoV config is unreadable ({exc}); re-run `modalink ingest`") from None


def is_real_view(yaw_deg: float) -> bool:
    """True for the real camera's heading (0 mod 360)."""
    return float(yaw_deg) % 360.0 == 0.0


class EmptyShare:
    """Mean share of empty depth pixels per drive and view yaw (the manifest's ``view_empty_fraction``)."""

    def __init__(self) -> None:
        self._sum: dict[str, dict[float, list[float]]] = defaultdict(lambda: defaultdict(lambda: [0.0, 0]))

    def add(self, drive: str, yaw_deg: float, depth_m: np.ndarray) -> None:
        """Count one view's empty pixels (depth 0)."""
        acc = self._sum[drive][float(yaw_deg)]
        acc[0] += float(np.count_nonzero(depth_m == 0)) / depth_m.size
        acc[1] += 1

    def fractions(self) -> dict[str, dict[str, float]]:
        """drive -> str(yaw) -> mean empty share, rounded to 1e-4."""
        return {d: {f"{y:g}": round(s / n, 4) for y, (s, n) in views.items()} for d, views in sorted(self._sum.items())}


def empty_view_warnings(fractions: dict[str, dict[str, float]], excess: float) -> list[str]:
    """One line per (drive, yaw) whose view is emptier than the drive's fullest view by more than ``excess``.

    A 360 deg LiDAR fills every heading about equally; a front-facing one leaves the rear views empty.
    """
    out = []
    for drive, views in sorted(fractions.items()):
        if not views:
            continue
        best = min(views.values())
        for yaw, frac in views.items():
            if frac - best > excess:
                out.append(f"drive {drive}: view yaw {yaw} deg is {frac:.0%} empty (its fullest view {best:.0%}); "
                           f"the LiDAR does not see that way: take {yaw} out of map.view_yaws_deg or map this drive on its own")
    return out


def iter_view_batches(sets: Sequence[_ShardSet], yaws_deg: Sequence[float], fov: FovConfig, batch_size: int,
                      empty: EmptyShare | None = None,
                      offsets_deg: Sequence[float] = (0.0,)) -> Iterator[tuple[dict[str, list], np.ndarray]]:
    """Stream (metadata columns, depth_m (B * n, H, W) float32) over all (keyframe, view) rows.

    Metadata: ``drive``, ``keyframe_index``, ``view_yaw_deg``, ``stamp_ns``, ``T_world_cam`` (the view's
    camera pose, 16 floats row-major), ``world_frame``. ``offsets_deg`` (n of them, 0 first): each view's
    depth images at its yaw plus each offset, consecutive in the batch, and (n > 1) metadata
    ``view_jitter.USED_KEY``: which of them join the view's pool (stages/index/view_jitter.py);
    ``batch_size`` counts views. The empty share is the view's own image's.
    """
    yaws = [float(y) for y in yaws_deg]
    offsets = [float(o) for o in offsets_deg]
    render = any(not is_real_view(y + o) for y in yaws for o in offsets)
    columns = _META + (_RENDER if render else [])
    keys = ("drive", "keyframe_index", "view_yaw_deg", "stamp_ns", "T_world_cam", "world_frame")
    if len(offsets) > 1:
        keys = (*keys, USED_KEY)
    meta: dict[str, list] = {k: [] for k in keys}
    depths: list[np.ndarray] = []

    def flush():
        out = ({k: list(v) for k, v in meta.items()}, np.stack(depths).astype(np.float32))
        for v in meta.values():
            v.clear()
        depths.clear()
        return out

    for s in sets:
        for part, group, batch in iter_located_batches(s.parts, columns=columns):
            for row in batch.to_pylist():
                if row["drive_id"] != s.drive:
                    raise InputError(f"{part}: holds keyframes of drive {row['drive_id']!r}, but its shard set is drive "
                                     f"{s.drive!r} (a copied or renamed shard folder); ingest the log again as {s.drive!r}")
                for yaw, views, T_world_cam in _keyframe_views(row, yaws, fov, render, (part, group), offsets):
                    meta["drive"].append(row["drive_id"])
                    meta["keyframe_index"].append(int(row["keyframe_index"]))
                    meta["view_yaw_deg"].append(yaw)
                    meta["stamp_ns"].append(int(row["stamp_ns"]))
                    meta["T_world_cam"].append(T_world_cam)
                    meta["world_frame"].append(row["world_frame"])
                    depths.extend(views)
                    if len(offsets) > 1:
                        meta[USED_KEY].extend(renders_used(views))
                    if empty is not None:
                        empty.add(row["drive_id"], yaw, views[0])
                    if len(meta["drive"]) >= batch_size:
                        yield flush()
    if depths:
        yield flush()


def _keyframe_views(row: dict, yaws: list[float], fov: FovConfig, render: bool, where: tuple[Path, int],
                    offsets: Sequence[float] = (0.0,)):
    """(yaw, [depth_m at yaw + each offset], T_world_view as 16 floats) of each view of one shard row
    (``where``: part, row group)."""
    T_world_cam = np.asarray(row["T_world_cam"], np.float64).reshape(4, 4)
    stored = None
    if any(is_real_view(y + o) for y in yaws for o in offsets):
        stored = decode_cell(row["depth_png"], where[0], "depth_png", where[1]).astype(np.float32) * float(row["depth_scale_m"])
    if render:
        scan = decode_scan(row["scan_u16"], float(row["scan_range_unit_m"]))
        K = np.asarray(row["K"], np.float64).reshape(3, 3)
        T_cam_lidar = np.asarray(row["T_cam_lidar"], np.float64).reshape(4, 4)
        w, h = int(row["width"]), int(row["height"])
    for yaw in yaws:
        views = [stored if is_real_view(yaw + o) else render_view(scan, K, T_cam_lidar, w, h, fov, yaw_deg=yaw + o)[0]
                 for o in offsets]
        pose = row["T_world_cam"] if is_real_view(yaw) else T_world_view(T_world_cam, T_cam_lidar, yaw).reshape(-1).tolist()
        yield yaw, views, pose
