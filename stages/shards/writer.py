"""Shard sink: KeyframeRecords -> ``part-NNNNN.parquet`` files, each written atomically."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.shard import ROWS_PER_PART, ROWS_PER_ROW_GROUP, SHARD_SCHEMA, KeyframeRecord
from stages.io.atomic import atomic_path
from stages.shards.codec import depth_to_u16, encode_png, encode_scan, flat


def record_to_row(rec: KeyframeRecord) -> dict:
    """Encode one record into a dict of shard column values."""
    return {
        "drive_id": rec.drive_id,
        "keyframe_index": int(rec.keyframe_index),
        "frame_index": int(rec.frame_index),
        "stamp_ns": int(rec.stamp_ns),
        "lidar_stamp_ns": int(rec.lidar_stamp_ns),
        "travelled_m": float(rec.travelled_m),
        "T_world_cam": flat(rec.T_world_cam),
        "T_world_lidar": flat(rec.T_world_lidar),
        "T_cam_lidar": flat(rec.T_cam_lidar),
        "K": flat(rec.K),
        "width": int(rec.rgb.shape[1]),
        "height": int(rec.rgb.shape[0]),
        "rgb_png": encode_png(rec.rgb),
        "depth_png": encode_png(depth_to_u16(rec.depth_m, rec.depth_scale_m)),
        "mask_png": encode_png(rec.mask.astype(np.uint8)),
        "depth_scale_m": float(rec.depth_scale_m),
        "scan_u16": encode_scan(rec.scan_xyz, rec.scan_range_unit_m),
        "scan_range_unit_m": float(rec.scan_range_unit_m),
        "crop_top": int(rec.crop_top),
        "crop_bottom": int(rec.crop_bottom),
        "source_width": int(rec.source_width),
        "source_height": int(rec.source_height),
        "K_source": flat(rec.K_source),
        "world_frame": rec.world_frame,
        "source": rec.source,
        "camera_topic": rec.camera_topic,
        "lidar_topic": rec.lidar_topic,
    }


def part_name(part_index: int) -> str:
    """File name of shard part ``part_index``."""
    return f"part-{part_index:05d}.parquet"


def write_part(path: Path, rows: list[dict]) -> None:
    """Write one Parquet part (zstd, bounded row groups) atomically."""
    table = pa.Table.from_pylist(rows, schema=SHARD_SCHEMA)
    with atomic_path(path) as tmp:
        pq.write_table(
            table,
            tmp,
            compression="zstd",
            row_group_size=ROWS_PER_ROW_GROUP,
            use_dictionary=["drive_id", "world_frame", "source", "camera_topic", "lidar_topic"],
            write_statistics=["drive_id", "keyframe_index", "stamp_ns"],
            write_page_checksum=True,  # readers verify each page's CRC: a flipped bit is named, not decoded
        )


class ShardSink:
    """Buffers rows and flushes full parts; ``close()`` flushes the last one. Returns written paths."""

    def __init__(self, folder: Path, rows_per_part: int = ROWS_PER_PART, first_part: int = 0):
        self.folder = Path(folder)
        self.rows_per_part = rows_per_part
        self.part_index = first_part
        self.rows: list[dict] = []
        self.paths: list[Path] = []

    def add(self, rec: KeyframeRecord) -> None:
        """Add one keyframe; flushes a part when full."""
        self.add_row(record_to_row(rec))

    def add_row(self, row: dict) -> None:
        """Add one already encoded row (see :func:`record_to_row`); flushes a part when full."""
        self.rows.append(row)
        if len(self.rows) >= self.rows_per_part:
            self.flush()

    def flush(self) -> None:
        """Write buffered rows as the next part."""
        if not self.rows:
            return
        path = self.folder / part_name(self.part_index)
        write_part(path, self.rows)
        self.paths.append(path)
        self.part_index += 1
        self.rows = []

    def close(self) -> list[Path]:
        """Flush and return all part paths written by this sink."""
        self.flush()
        return self.paths


def write_records(folder: Path, records: Iterable[KeyframeRecord], rows_per_part: int = ROWS_PER_PART) -> list[Path]:
    """Convenience: write all records to ``folder`` as parts; returns the part paths."""
    sink = ShardSink(folder, rows_per_part)
    for rec in records:
        sink.add(rec)
    return sink.close()
