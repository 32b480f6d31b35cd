"""The keyframe shard contract: one Parquet row per keyframe (cropped RGB + completed depth + geometry).

Layout: ``<workspace>/shards/<drive_id>/part-NNNNN.parquet`` plus ``manifest.json`` (a shard-set manifest).
Pixels are binary PNG columns (RGB 8-bit, depth 16-bit in units of ``depth_scale_m``, mask 8-bit), so
duckdb/polars read the table without modalink and any PNG decoder opens a pixel cell.

Matrices are row-major float64 lists: ``T_a_b`` (16 values) maps points in frame b into frame a;
``K`` (9 values) is the intrinsic matrix of the cropped-and-resized image.

Depth mask values: 0 = empty, 1 = measured (a LiDAR return), 2 = interpolated (paper eq. 2).

The full LiDAR scan is kept (``scan_u16``) so that build-map can render the depth image a camera at
the same place would see looking any other way (virtual views). It is bounded: points beyond the FoV's
``max_depth_m``, non-finite points and the ego vehicle's points are dropped. Encoding (LiDAR frame, polar):
azimuth ``atan2(y, x)`` in steps of 2 pi / 65536, elevation ``atan2(z, hypot(x, y))`` in steps of
(pi / 2) / 32767 (both two's complement), range in units of ``scan_range_unit_m``; three uint16 planes (all
azimuths, then elevations, then ranges), each as its first value followed by successive differences modulo
2**16 (decoding is a cumulative sum in uint16, exact). Scan order makes neighbouring points close, so the
differences are small and compress well; angles this fine (0.003-0.006 deg) keep a rendered point in its
pixel (x, y, z in 5 mm steps moved a tenth of the pixels of a KITTI view).

Version history:
    1.0 -- first version.
    2.0 -- ``scan_u16`` + ``scan_range_unit_m`` (the bounded full scan) replace ``cloud_xyz_f32`` (the points in
        the camera frustum only); readers refuse 1.x shards (re-ingest).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from schemas.versioning import ContractVersion

SHARD_CONTRACT = ContractVersion("modalink.shard", 2, 0)
# 1.1: ``content_sha256`` seals the manifest (schemas.versioning.seal): an edited 1.1 manifest is refused
SHARD_SET_CONTRACT = ContractVersion("modalink.shard_set", 1, 1)

MASK_EMPTY = 0
MASK_MEASURED = 1
MASK_INTERPOLATED = 2

_mat16 = pa.list_(pa.float64(), 16)
_mat9 = pa.list_(pa.float64(), 9)

SHARD_SCHEMA = pa.schema(
    [
        pa.field("drive_id", pa.string(), nullable=False),
        pa.field("keyframe_index", pa.int32(), nullable=False),  # 0.. within the drive
        pa.field("frame_index", pa.int32(), nullable=False),  # index of the camera frame in the log
        pa.field("stamp_ns", pa.int64(), nullable=False),  # camera stamp
        pa.field("lidar_stamp_ns", pa.int64(), nullable=False),
        pa.field("travelled_m", pa.float64(), nullable=False),
        pa.field("T_world_cam", _mat16, nullable=False),
        pa.field("T_world_lidar", _mat16, nullable=False),
        pa.field("T_cam_lidar", _mat16, nullable=False),
        pa.field("K", _mat9, nullable=False),  # after crop + resize
        pa.field("width", pa.int32(), nullable=False),
        pa.field("height", pa.int32(), nullable=False),
        pa.field("rgb_png", pa.binary(), nullable=False),
        pa.field("depth_png", pa.binary(), nullable=False),  # uint16, depth_m = value * depth_scale_m
        pa.field("mask_png", pa.binary(), nullable=False),
        pa.field("depth_scale_m", pa.float32(), nullable=False),
        # The bounded full scan (LiDAR frame; encoding in the module docstring): build-map renders virtual
        # views from it, training re-projects it with the paper's augmentation (rotate +-5 deg, shift +-0.1 m).
        pa.field("scan_u16", pa.binary(), nullable=False),
        pa.field("scan_range_unit_m", pa.float64(), nullable=False),
        # Crop window in the original image (rows [crop_top, crop_bottom), all columns) and original K.
        pa.field("crop_top", pa.int32(), nullable=False),
        pa.field("crop_bottom", pa.int32(), nullable=False),
        pa.field("source_width", pa.int32(), nullable=False),
        pa.field("source_height", pa.int32(), nullable=False),
        pa.field("K_source", _mat9, nullable=False),
        pa.field("world_frame", pa.string(), nullable=False),
        pa.field("source", pa.string(), nullable=False),  # log file name (no directories)
        pa.field("camera_topic", pa.string(), nullable=False),
        pa.field("lidar_topic", pa.string(), nullable=False),
    ],
    metadata=SHARD_CONTRACT.metadata(),
)

def scan_unit_for(max_range_m: float) -> float:
    """The range step of a scan bounded at ``max_range_m``: the bound spread over uint16 (1.2 mm at 80 m)."""
    return max(float(max_range_m), 1.0) / 65535.0


# Rows per Parquet row group: 16 keyframes (~20 MB at the paper preset) keeps streaming reads bounded in memory,
# and ingest writes each group while the next keyframes are transformed (only the last one is left at the end).
ROWS_PER_ROW_GROUP = 16
# Rows per part: the unit of an interrupted ingest's resume and of shard verification (a part appears only
# when complete); ingest holds at most one row group of rows in memory, whatever the drive's length.
ROWS_PER_PART = 128


@dataclass
class KeyframeRecord:
    """One keyframe, decoded: what a shard row holds, as arrays (the shard sink encodes the pixels)."""

    drive_id: str
    keyframe_index: int
    frame_index: int
    stamp_ns: int
    lidar_stamp_ns: int
    travelled_m: float
    T_world_cam: np.ndarray  # (4, 4)
    T_world_lidar: np.ndarray  # (4, 4)
    T_cam_lidar: np.ndarray  # (4, 4)
    K: np.ndarray  # (3, 3) after crop + resize
    rgb: np.ndarray  # (H, W, 3) uint8, RGB order
    depth_m: np.ndarray  # (H, W) float32, 0 = empty
    mask: np.ndarray  # (H, W) uint8: MASK_EMPTY / MASK_MEASURED / MASK_INTERPOLATED
    scan_xyz: np.ndarray  # (N, 3) float32, LiDAR frame: the bounded full scan (ego vehicle removed)
    crop_top: int
    crop_bottom: int
    source_width: int
    source_height: int
    K_source: np.ndarray  # (3, 3)
    world_frame: str
    source: str
    camera_topic: str
    lidar_topic: str
    depth_scale_m: float = 0.002
    scan_range_unit_m: float = 80.0 / 65535  # range step of the stored scan (see scan_unit_for)
    extra: dict = field(default_factory=dict)
