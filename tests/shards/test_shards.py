"""Shard sink/reader round trip, contract versions, and reading without modalink (duckdb, plain PNG)."""
from __future__ import annotations

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from schemas.errors import InputError, SchemaVersionError
from schemas.shard import (
    MASK_INTERPOLATED,
    MASK_MEASURED,
    SHARD_CONTRACT,
    SHARD_SCHEMA,
    KeyframeRecord,
)
from stages.shards.codec import decode_scan, encode_scan
from stages.shards.reader import iter_records, list_parts, read_meta
from stages.shards.writer import write_records


def make_record(i: int, w: int = 40, h: int = 16) -> KeyframeRecord:
    rng = np.random.default_rng(i)
    depth = np.zeros((h, w), np.float32)
    depth[h // 2:, :] = 7.25 + i
    mask = np.where(depth > 0, MASK_MEASURED, 0).astype(np.uint8)
    mask[-1, :] = MASK_INTERPOLATED
    T = np.eye(4)
    T[0, 3] = 5.0 * i
    return KeyframeRecord(
        drive_id="d0", keyframe_index=i, frame_index=10 * i, stamp_ns=1_000_000_000 * i + 7, lidar_stamp_ns=1_000_000_000 * i,
        travelled_m=5.0 * i, T_world_cam=T, T_world_lidar=T, T_cam_lidar=np.eye(4),
        K=np.array([[100.0, 0, 20], [0, 100.0, 8], [0, 0, 1]]),
        rgb=rng.integers(0, 255, (h, w, 3), dtype=np.uint8), depth_m=depth, mask=mask,
        scan_xyz=rng.normal(size=(5, 3)).astype(np.float32), crop_top=3, crop_bottom=19,
        source_width=w, source_height=19, K_source=np.eye(3), world_frame="map", source="x.mcap",
        camera_topic="/cam", lidar_topic="/lidar",
    )


def test_round_trip_exact(tmp_path):
    recs = [make_record(i) for i in range(5)]
    parts = write_records(tmp_path, recs, rows_per_part=2)
    assert [p.name for p in parts] == ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    back = list(iter_records(list_parts(tmp_path)))
    assert len(back) == 5
    for a, b in zip(recs, back):
        assert np.array_equal(a.rgb, b.rgb)
        assert np.allclose(a.depth_m, b.depth_m, atol=0.001)  # 2 mm units
        assert np.array_equal(a.mask, b.mask)
        assert np.abs(a.scan_xyz - b.scan_xyz).max() < 0.001  # uint16 polar steps: < 1 mm within a few metres
        assert np.array_equal(a.T_world_cam, b.T_world_cam)
        assert b.stamp_ns == a.stamp_ns
    meta = read_meta(list_parts(tmp_path))
    assert meta.column("keyframe_index").to_pylist() == [0, 1, 2, 3, 4]
    assert pq.ParquetFile(parts[0]).metadata.row_group(0).column(0).compression == "ZSTD"


def test_sink_writes_row_groups_as_they_fill_and_only_complete_parts_appear(tmp_path):
    from schemas.shard import ROWS_PER_ROW_GROUP
    from stages.shards.writer import ShardSink, record_to_row, write_part

    n = ROWS_PER_ROW_GROUP * 2 + 3
    rows = [record_to_row(make_record(i)) for i in range(n)]
    sink = ShardSink(tmp_path / "a", rows_per_part=n)
    for r in rows[:ROWS_PER_ROW_GROUP + 1]:
        sink.add_row(r)
    # the first row group is on disk already, under a temp name: the part itself is not visible yet
    assert not (tmp_path / "a" / "part-00000.parquet").exists() and len(list((tmp_path / "a").iterdir())) == 1
    for r in rows[ROWS_PER_ROW_GROUP + 1:]:
        sink.add_row(r)
    [part] = sink.close()
    md = pq.ParquetFile(part).metadata
    assert [md.row_group(g).num_rows for g in range(md.num_row_groups)] == [ROWS_PER_ROW_GROUP, ROWS_PER_ROW_GROUP, 3]
    write_part(tmp_path / "b.parquet", rows)  # the same rows in one call: the same bytes
    assert (tmp_path / "b.parquet").read_bytes() == part.read_bytes()
    assert [r.keyframe_index for r in iter_records([part])] == list(range(n))
    # an aborted part leaves nothing behind; parts ended before it stay
    sink = ShardSink(tmp_path / "c", rows_per_part=ROWS_PER_ROW_GROUP)
    for r in rows[:ROWS_PER_ROW_GROUP + 2]:
        sink.add_row(r)
    sink.abort()
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["part-00000.parquet"]


def test_readable_without_modalink(tmp_path):
    duckdb = pytest.importorskip("duckdb")
    write_records(tmp_path, [make_record(i) for i in range(3)])
    glob = str(tmp_path / "part-*.parquet")
    rows = duckdb.sql(f"select keyframe_index, travelled_m, width, height, T_world_cam[4] as x "
                      f"from read_parquet('{glob}') order by keyframe_index").fetchall()
    assert rows == [(0, 0.0, 40, 16, 0.0), (1, 5.0, 40, 16, 5.0), (2, 10.0, 40, 16, 10.0)]
    png, scale = duckdb.sql(f"select depth_png, depth_scale_m from read_parquet('{glob}') where keyframe_index = 1").fetchall()[0]
    depth = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth[-1, 0] == 4125 and abs(scale - 0.002) < 1e-9


def test_newer_major_refused_and_foreign_file_rejected(tmp_path):
    import pyarrow as pa

    table = pa.Table.from_pylist([], schema=SHARD_SCHEMA)
    newer_version = f"{SHARD_CONTRACT.major + 1}.0".encode()
    newer = SHARD_SCHEMA.with_metadata({b"modalink.schema": b"modalink.shard", b"modalink.schema_version": newer_version})
    pq.write_table(table.cast(newer), tmp_path / "part-00000.parquet")
    with pytest.raises(SchemaVersionError, match=rf"modalink.shard version {SHARD_CONTRACT.major + 1}.0 is newer than this modalink supports \({SHARD_CONTRACT}\)"):
        read_meta(list_parts(tmp_path))
    other = tmp_path / "o"
    other.mkdir()
    pq.write_table(pa.table({"a": [1]}), other / "part-00000.parquet")
    with pytest.raises(InputError, match="not a modalink.shard file"):
        read_meta(list_parts(other))
    (other / "part-00000.parquet").write_bytes(b"garbage")
    with pytest.raises(InputError, match="not a readable Parquet shard"):
        read_meta(list_parts(other))


def test_a_footer_string_that_is_not_utf8_is_one_line(tmp_path):
    import pyarrow as pa

    from stages.shards.verify import part_rows

    pq.write_table(pa.Table.from_pylist([], schema=SHARD_SCHEMA), tmp_path / "part-00000.parquet")
    part = tmp_path / "part-00000.parquet"
    data = bytearray(part.read_bytes())
    at = data.index(b"source_height")  # its column name in the footer's Thrift schema
    data[at + 4] ^= 0xFF  # no longer UTF-8: pyarrow raises UnicodeDecodeError, no ArrowException
    part.write_bytes(bytes(data))
    for read in (lambda: read_meta(list_parts(tmp_path)), lambda: part_rows(part)):
        with pytest.raises(InputError, match=r"part-00000.parquet: not a readable Parquet shard \(UnicodeDecodeError"):
            read()


def test_older_major_refused_naming_the_drive(tmp_path):
    import pyarrow as pa

    drive = tmp_path / "shards" / "town0_drive7"
    drive.mkdir(parents=True)
    old_schema = pa.schema([pa.field("drive_id", pa.string()), pa.field("cloud_xyz_f32", pa.binary())],
                           metadata={b"modalink.schema": b"modalink.shard", b"modalink.schema_version": b"1.0"})
    pq.write_table(pa.Table.from_pylist([{"drive_id": "town0_drive7", "cloud_xyz_f32": b""}], schema=old_schema),
                   drive / "part-00000.parquet")
    with pytest.raises(SchemaVersionError, match=rf"^drive town0_drive7: shard contract 1.0 is older than {SHARD_CONTRACT} .*"
                                                 rf"re-ingest with modalink >= shard contract {SHARD_CONTRACT}: `modalink ingest LOG`$"):
        read_meta(list_parts(drive))


def test_scan_encoding_round_trip_and_bounds():
    rng = np.random.default_rng(3)
    unit = 80.0 / 65535
    # Neighbouring points far apart (azimuth +179 deg then -179 deg, ranges 80 m then 1 m): differences wrap around.
    pts = np.concatenate([rng.uniform(-45, 45, (1000, 3)), [[-79.9, 0.5, 0.0], [-0.99, -0.01, -0.1], [0.0, 0.0, 0.0]]])
    pts = pts.astype(np.float32)
    back = decode_scan(encode_scan(pts, unit), unit)
    assert back.shape == pts.shape and back.dtype == np.float32
    rng_m = np.linalg.norm(pts.astype(np.float64), axis=1)
    # Error bound: half an azimuth step (2 pi / 65536) and elevation step at the point's range + half a range unit.
    bound = rng_m * (np.pi / 65536 + np.pi / 4 / 32767) + unit / 2 + 1e-5
    assert np.all(np.linalg.norm(back - pts, axis=1) <= bound)
    assert len(encode_scan(pts, unit)) == 6 * len(pts)  # 3 x uint16 per point
    with pytest.raises(InputError, match=r"lies 81.0 m away, beyond 80.0 m of the scan encoding; lower fov.max_depth_m"):
        encode_scan(np.array([[81.0, 0, 0]]), unit)
    with pytest.raises(InputError, match="scan cell has a length that is not 3 planes"):
        decode_scan(b"\x00" * 8, unit)
