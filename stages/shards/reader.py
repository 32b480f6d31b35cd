"""Shard reader: streams keyframes from Parquet parts, row group by row group (bounded memory)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from schemas.errors import InputError, SchemaVersionError
from schemas.shard import SHARD_CONTRACT, KeyframeRecord
from schemas.versioning import read_metadata_version
from stages.shards.codec import decode_png, decode_scan

# Columns that are cheap to load for a whole drive (poses, ids): what mining and maps need up front.
META_COLUMNS = ["drive_id", "keyframe_index", "frame_index", "stamp_ns", "travelled_m", "T_world_cam", "world_frame"]


def list_parts(folder: Path) -> list[Path]:
    """Sorted part files of one drive's shard folder."""
    return sorted(Path(folder).glob("part-*.parquet"))


def open_part(path: Path) -> pq.ParquetFile:
    """Open a part and check its contract version; its pages' CRCs are verified as they are read."""
    try:
        pf = pq.ParquetFile(path, page_checksum_verification=True)
    except (pa.ArrowException, OSError, ValueError) as exc:  # UnicodeDecodeError: a damaged footer string
        raise InputError(f"{path}: not a readable Parquet shard ({type(exc).__name__}: {exc}); re-run ingest for "
                         "this drive") from None
    major, minor = read_metadata_version(pf.schema_arrow.metadata, SHARD_CONTRACT, str(path))
    if major < SHARD_CONTRACT.major:
        # Older shards lack what this modalink needs (the full scan for virtual views): never guess.
        drive = Path(path).parent.name
        raise SchemaVersionError(
            f"drive {drive}: shard contract {major}.{minor} is older than {SHARD_CONTRACT} ({path}); "
            f"re-ingest with modalink >= shard contract {SHARD_CONTRACT}: `modalink ingest LOG`"
        )
    return pf


# Numbers a keyframe is useless without: poses, calibration and the distance travelled must be finite, and the
# scales that turn stored integers into metres finite and > 0. A crafted or damaged part can hold NaN, inf or 0
# in a valid Parquet with a resealed manifest; caught here, it is one line, not a NaN map or a LinAlgError.
_FINITE_COLUMNS = ("travelled_m", "T_world_cam", "T_world_lidar", "T_cam_lidar", "K", "K_source")
_POSITIVE_COLUMNS = ("depth_scale_m", "scan_range_unit_m")


def read_row_group(pf: pq.ParquetFile, path: Path, group: int, columns: list[str] | None = None) -> pa.Table:
    """Row group ``group`` of an open part; a corrupt page or a non-finite pose, calibration or scale is an
    InputError naming file, column and row group."""
    try:
        table = pf.read_row_group(group, columns=columns)
    except (pa.ArrowException, OSError) as exc:
        # Read the columns one by one to name the one whose pages are corrupt.
        bad = "?"
        for col in columns or pf.schema_arrow.names:
            try:
                pf.read_row_group(group, columns=[col])
            except (pa.ArrowException, OSError):
                bad = col
                break
        raise InputError(f"{path}: column {bad}, row group {group}: corrupt data ({_first_line(exc)}); "
                         f"re-ingest the drive") from None
    check_numbers(table, path, group)
    return table


def check_numbers(table: pa.Table, path: Path, group: int) -> None:
    """Raise InputError on the first row of ``table`` whose pose, calibration or scale is not a usable number."""
    for name in (*_FINITE_COLUMNS, *_POSITIVE_COLUMNS):
        if name not in table.column_names:
            continue
        col = table.column(name).combine_chunks()
        if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
            values = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64)
            rows = pc.list_parent_indices(col).to_numpy(zero_copy_only=False)
        else:
            values = col.to_numpy(zero_copy_only=False).astype(np.float64)
            rows = np.arange(len(values))
        bad = ~np.isfinite(values) if name in _FINITE_COLUMNS else ~(np.isfinite(values) & (values > 0))
        if bad.any():
            want = "NaN or inf" if name in _FINITE_COLUMNS else "a value that is not a number > 0"
            raise InputError(f"{path}: column {name}, row group {group}, row {int(rows[np.argmax(bad)])}: {want} "
                             f"(a damaged or crafted part); re-ingest the drive")


def decode_cell(data: bytes, path: Path, column: str, group: int, color: bool = False) -> np.ndarray:
    """Decode one PNG cell; a corrupt cell is an InputError naming file, column and row group."""
    try:
        return decode_png(data, color=color)
    except InputError as exc:
        raise InputError(f"{path}: column {column}, row group {group}: {exc}") from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def read_meta(parts: Sequence[Path]) -> pa.Table:
    """The light columns of all parts concatenated (no pixels)."""
    tables = []
    for p in parts:
        pf = open_part(p)
        tables.extend(read_row_group(pf, p, g, META_COLUMNS) for g in range(pf.num_row_groups))
    if not tables:
        raise InputError("no shard parts to read; run `modalink ingest` first")
    return pa.concat_tables(tables)


def iter_batches(parts: Sequence[Path], columns: list[str] | None = None) -> Iterator[pa.RecordBatch]:
    """Stream record batches (one per row group) across parts."""
    for _path, _group, batch in iter_located_batches(parts, columns):
        yield batch


def iter_located_batches(parts: Sequence[Path], columns: list[str] | None = None) -> Iterator[tuple[Path, int, pa.RecordBatch]]:
    """Stream ``(part, row group, batch)`` across parts (where a batch came from, for error lines)."""
    for path in parts:
        pf = open_part(path)
        for i in range(pf.num_row_groups):
            for batch in read_row_group(pf, path, i, columns).to_batches():
                yield path, i, batch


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
        scan_xyz=decode_scan(row["scan_u16"], float(row["scan_range_unit_m"])),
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
        scan_range_unit_m=float(row["scan_range_unit_m"]),
    )


def iter_records(parts: Sequence[Path]) -> Iterator[KeyframeRecord]:
    """Stream decoded KeyframeRecords across parts."""
    for batch in iter_batches(parts):
        for row in batch.to_pylist():
            yield row_to_record(row)
