"""Shard reader: streams keyframes from Parquet parts, row group by row group (bounded memory)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import InputError
from schemas.shard import SHARD_CONTRACT, KeyframeRecord
from schemas.versioning import read_metadata_version
from stages.shards.codec import decode_png

# Columns that are cheap to load for a whole drive (poses, ids): what mining and maps need up front.
META_COLUMNS = ["drive_id", "keyframe_index", "frame_index", "stamp_ns", "travelled_m", "T_world_cam", "world_frame"]


def list_parts(folder: Path) -> list[Path]:
    """Sorted part files of one drive's shard folder."""
    return sorted(Path(folder).glob("part-*.parquet"))


def open_part(path: Path) -> pq.ParquetFile:
    """Open a part and check its contract version."""
    try:
        pf = pq.ParquetFile(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise InputError(f"{path}: not a readable Parquet shard ({exc}); re-run ingest for this drive") from None
    read_metadata_version(pf.schema_arrow.metadata, SHARD_CONTRACT, str(path))
    return pf


def read_meta(parts: Sequence[Path]) -> pa.Table:
    """The light columns of all parts concatenated (no pixels)."""
    tables = [open_part(p).read(columns=META_COLUMNS) for p in parts]
    if not tables:
        raise InputError("no shard parts to read; run `modalink ingest` first")
    return pa.concat_tables(tables)


def iter_batches(parts: Sequence[Path], columns: list[str] | None = None) -> Iterator[pa.RecordBatch]:
    """Stream record batches (one per row group) across parts."""
    for path in parts:
        pf = open_part(path)
        for i in range(pf.num_row_groups):
            yield from pf.read_row_group(i, columns=columns).to_batches()


def row_to_record(row: dict) -> KeyframeRecord:
    """Decode one shard row (as a python dict) into a KeyframeRecord."""
    scale = float(row["depth_scale_m"])
    depth = decode_png(row["depth_png"]).astype(np.float32) * scale
    return KeyframeRecord(
        drive_id=row["drive_id"],
        keyframe_index=row["keyframe_index"],
        frame_index=row["frame_index"],
        stamp_ns=row["stamp_ns"],
        lidar_stamp_ns=row["lidar_stamp_ns"],
        travelled_m=row["travelled_m"],
        T_world_cam=np.array(row["T_world_cam"]).reshape(4, 4),
        T_world_lidar=np.array(row["T_world_lidar"]).reshape(4, 4),
        T_cam_lidar=np.array(row["T_cam_lidar"]).reshape(4, 4),
        K=np.array(row["K"]).reshape(3, 3),
        rgb=decode_png(row["rgb_png"], color=True),
        depth_m=depth,
        mask=decode_png(row["mask_png"]),
        cloud_xyz=np.frombuffer(row["cloud_xyz_f32"], dtype="<f4").reshape(-1, 3),
        crop_top=row["crop_top"],
        crop_bottom=row["crop_bottom"],
        source_width=row["source_width"],
        source_height=row["source_height"],
        K_source=np.array(row["K_source"]).reshape(3, 3),
        world_frame=row["world_frame"],
        source=row["source"],
        camera_topic=row["camera_topic"],
        lidar_topic=row["lidar_topic"],
        depth_scale_m=scale,
    )


def iter_records(parts: Sequence[Path]) -> Iterator[KeyframeRecord]:
    """Stream decoded KeyframeRecords across parts."""
    for batch in iter_batches(parts):
        for row in batch.to_pylist():
            yield row_to_record(row)
