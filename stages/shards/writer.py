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


_PART_OPTIONS = dict(
    compression="zstd",
    use_dictionary=["drive_id", "world_frame", "source", "camera_topic", "lidar_topic"],
    write_statistics=["drive_id", "keyframe_index", "stamp_ns"],
    write_page_checksum=True,  # readers verify each page's CRC: a flipped bit is named, not decoded
)


class _OpenPart:
    """A part being written: a temp file beside its final name, one row group appended at a time;
    ``close`` makes it durable and renames it into place, ``abort`` removes it."""

    def __init__(self, path: Path):
        self._atomic = atomic_path(path)
        self._writer = pq.ParquetWriter(self._atomic.__enter__(), SHARD_SCHEMA, **_PART_OPTIONS)

    def write_group(self, rows: list[dict]) -> None:
        self._writer.write_table(pa.Table.from_pylist(rows, schema=SHARD_SCHEMA))

    def close(self) -> None:
        self._writer.close()
        self._atomic.__exit__(None, None, None)

    def abort(self) -> None:
        self._writer.close()
        err = RuntimeError("shard part aborted")
        self._atomic.__exit__(type(err), err, None)  # atomic_path's failure path: the temp file is removed


def write_part(path: Path, rows: list[dict]) -> None:
    """Write one Parquet part (zstd, row groups of ``ROWS_PER_ROW_GROUP``) atomically."""
    part = _OpenPart(path)
    try:
        for i in range(0, len(rows), ROWS_PER_ROW_GROUP):
            part.write_group(rows[i:i + ROWS_PER_ROW_GROUP])
    except BaseException:
        part.abort()
        raise
    part.close()


class ShardSink:
    """Writes rows into parts of ``rows_per_part``; ``close()`` ends the last one. Returns written paths.

    Each row group is written as soon as it is full, so encoding and compressing a part overlaps with
    the work that produces its rows, and only the last row group is left for the part's end. A part
    appears under its name only when complete.
    """

    def __init__(self, folder: Path, rows_per_part: int = ROWS_PER_PART, first_part: int = 0):
        self.folder = Path(folder)
        self.rows_per_part = rows_per_part
        self.part_index = first_part
        self.rows_in_part = 0
        self._group: list[dict] = []
        self._open: _OpenPart | None = None
        self.paths: list[Path] = []

    def add(self, rec: KeyframeRecord) -> None:
        """Add one keyframe; ends a part when full."""
        self.add_row(record_to_row(rec))

    def add_row(self, row: dict) -> None:
        """Add one already encoded row (see :func:`record_to_row`); ends a part when full."""
        self._group.append(row)
        self.rows_in_part += 1
        if len(self._group) >= ROWS_PER_ROW_GROUP:
            self._write_group()
        if self.rows_in_part >= self.rows_per_part:
            self.flush()

    def _write_group(self) -> None:
        if self._open is None:
            self._open = _OpenPart(self.folder / part_name(self.part_index))
        self._open.write_group(self._group)
        self._group = []

    def flush(self) -> None:
        """End the part being written (its last row group, then the file in place)."""
        if not self.rows_in_part:
            return
        if self._group:
            self._write_group()
        self._open.close()
        self.paths.append(self.folder / part_name(self.part_index))
        self._open, self.rows_in_part = None, 0
        self.part_index += 1

    def abort(self) -> None:
        """Drop the part being written (its temp file); parts already ended stay."""
        if self._open is not None:
            self._open.abort()
        self._open, self._group, self.rows_in_part = None, [], 0

    def close(self) -> list[Path]:
        """End the last part and return all part paths written by this sink."""
        self.flush()
        return self.paths


def write_records(folder: Path, records: Iterable[KeyframeRecord], rows_per_part: int = ROWS_PER_PART) -> list[Path]:
    """Convenience: write all records to ``folder`` as parts; returns the part paths."""
    sink = ShardSink(folder, rows_per_part)
    for rec in records:
        sink.add(rec)
    return sink.close()
