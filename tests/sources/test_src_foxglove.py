"""MCAP logs in Foxglove's protobuf schemas (as the Foxglove SDK and converters such as nuscenes2mcap write
them) ingest into the same shards as the ROS 2 CDR log they were converted from; their bad messages and
schemas stop ingest with one clear line."""
from __future__ import annotations

import json
import re
from pathlib import Path

import fixtures_logs as fx
import numpy as np
import pytest
from needs_extra import require_extra

from pipeline.config import build_config
from schemas.errors import InputError
from stages.ingest.run import ingest_log
from stages.shards.reader import iter_records, list_parts
from stages.sources.foxglove import _timestamp_ns, _wire_field
from stages.sources.mcap_reader import McapDriveLog

CFG = build_config("tiny", None, ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60"])
HEADER = build_config("tiny", None, ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60",
                                     "source.heavy_stamps=header"])


@pytest.fixture(scope="module")
def foxglove():
    require_extra("foxglove_schemas_protobuf", "test")
    require_extra("mcap_protobuf.writer", "test")
    import foxglove_logs

    return foxglove_logs


@pytest.fixture(scope="module")
def cdr_drive(tmp_path_factory):
    """A 16-frame CDR drive (keyframes 0, 5, 10, 15) and its records as ingested."""
    tmp = tmp_path_factory.mktemp("cdr")
    log = fx.write_mcap_drive(tmp / "d.mcap", n_frames=16, compression="zstd", heavy_chunks=True)
    res = ingest_log(log, tmp / "ws", CFG, "d")
    return log, list(iter_records(list_parts(res.shard_dir)))


def _records(log: Path, tmp: Path, cfg=CFG):
    res = ingest_log(log, tmp, cfg, "f")
    return res, list(iter_records(list_parts(res.shard_dir)))


def _assert_same(a, b, atol_depth=0.0):
    assert len(a) == len(b) == 4 and [r.frame_index for r in a] == [r.frame_index for r in b] == [0, 5, 10, 15]
    for x, y in zip(a, b, strict=True):
        assert x.stamp_ns == y.stamp_ns and x.lidar_stamp_ns == y.lidar_stamp_ns
        assert np.array_equal(x.rgb, y.rgb)
        assert np.allclose(x.T_world_cam, y.T_world_cam, atol=1e-12)
        assert np.array_equal(np.isfinite(x.depth_m) & (x.depth_m > 0), np.isfinite(y.depth_m) & (y.depth_m > 0))
        assert np.allclose(x.depth_m, y.depth_m, atol=atol_depth, equal_nan=True)


@pytest.mark.parametrize("as_png,compression,chunk_size,single", [
    (False, "zstd", 1 << 20, False),  # raw images, several messages per compressed chunk
    (True, "none", 700, True),        # PNG images, small uncompressed chunks: unread chunks stamped from prefixes;
                                      # one FrameTransform per message
    (False, "lz4", 600, False),       # compressed chunks of their own: stamped from log times, confirmed when read
])
def test_foxglove_log_ingests_into_the_shards_of_its_cdr_source(tmp_path, foxglove, cdr_drive, as_png, compression,
                                                                chunk_size, single):
    src, want = cdr_drive
    log = foxglove.foxglove_copy(src, tmp_path / "fox.mcap", as_png=as_png, compression=compression,
                                 chunk_size=chunk_size, single_transforms=single)
    res, got = _records(log, tmp_path / "ws")
    _assert_same(want, got)
    manifest = json.loads((res.shard_dir / "manifest.json").read_text())
    assert manifest["pose_source"] == "/pose"
    # the planned stamps are the header stamps, whichever way each was learnt
    _, full = _records(log, tmp_path / "ws_header", HEADER)
    _assert_same(got, full)


def test_foxglove_log_without_summary_is_streamed_to_the_same_shards(tmp_path, foxglove, cdr_drive):
    src, want = cdr_drive
    log = foxglove.foxglove_copy(src, tmp_path / "fox.mcap", compression="zstd", chunk_size=4096)
    fx._strip_summary(log)
    _, got = _records(log, tmp_path / "ws")
    _assert_same(want, got)


def test_point_cloud_pose_is_applied(tmp_path, foxglove, cdr_drive):
    # points stored relative to an origin 2 m behind and yawed 30 deg, which the message's pose gives back
    from scipy.spatial.transform import Rotation

    src, want = cdr_drive
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    T[:3, 3] = [-2.0, 0.5, 0.1]
    log = foxglove.foxglove_copy(src, tmp_path / "fox.mcap", T_frame_cloud=T)
    _, got = _records(log, tmp_path / "ws")
    # float32 storage of the moved points: depth equal to well under a millimetre
    _assert_same(want, got, atol_depth=1e-4)
    # ... and not by accident: without the pose the depth images differ
    idx = McapDriveLog(log)
    try:
        ref = idx.index(CFG.source).lidar[0]
        (_, xyz), = idx.read_clouds([ref])
    finally:
        idx.close()
    direct = fx.expected_cloud(0, 40)
    assert np.allclose(xyz, direct, atol=1e-5)


def test_prefix_gives_the_stamp_and_the_frame_only_where_it_reaches(foxglove):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    m = CompressedImage(frame_id="cam_front", data=bytes(5000), format="jpeg")
    m.timestamp.seconds, m.timestamp.nanos = 1_700_000_123, 456_789_012
    raw = m.SerializeToString()
    stamp = _wire_field(raw[:96], CompressedImage.DESCRIPTOR.fields_by_name["timestamp"].number)
    assert _timestamp_ns(stamp) == 1_700_000_123_456_789_012
    frame_no = CompressedImage.DESCRIPTOR.fields_by_name["frame_id"].number
    assert _wire_field(raw[:96], frame_no) is None  # frame_id is serialised after the 5000-byte data
    assert _wire_field(raw, frame_no) == b"cam_front"


def _rewrite(src: Path, dst: Path, edit=None, schema_data=None, encoding=None) -> Path:
    """Copy an MCAP record by record (mcap's reader and writer), changing what the callbacks return:
    ``edit(schema, message)`` -> message bytes, ``schema_data(schema)`` -> schema bytes,
    ``encoding(channel)`` -> the channel's message encoding."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as fin, open(dst, "wb") as fout:
        reader = make_reader(fin)
        w = Writer(fout)
        w.start(profile="", library="tests")
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema.id not in schemas:
                data = schema_data(schema) if schema_data else schema.data
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, data)
            if channel.id not in channels:
                enc = encoding(channel) if encoding else channel.message_encoding
                channels[channel.id] = w.register_channel(channel.topic, enc, schemas[schema.id])
            data = edit(schema, message) if edit else message.data
            w.add_message(channels[channel.id], log_time=message.log_time, publish_time=message.publish_time, data=data)
        w.finish()
    return dst


def _cut_cloud(schema_name, data):
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    if schema_name != "foxglove.PointCloud":
        return data
    m = PointCloud.FromString(data)
    m.data = m.data[:-3]  # no longer a whole number of points
    return m.SerializeToString()


def _short_k(schema_name, data):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    if schema_name != "foxglove.CameraCalibration":
        return data
    m = CameraCalibration.FromString(data)
    del m.K[4:]
    return m.SerializeToString()


@pytest.mark.parametrize("edit,why", [
    (_cut_cloud, r"bad.mcap: /lidar/points at log time \d+ ns: PointCloud data has \d+ bytes, not a whole number of "
                 r"16-byte points; the message is truncated"),
    (_short_k, r"bad.mcap: /camera/calibration at log time \d+ ns: CameraCalibration K has 4 values, not 9"),
])
def test_malformed_foxglove_message_stops_ingest_with_one_clear_line(tmp_path, foxglove, cdr_drive, run_cli, edit,
                                                                     why):
    src, _ = cdr_drive
    log = foxglove.foxglove_copy(src, tmp_path / "fox.mcap")
    bad = _rewrite(log, tmp_path / "bad.mcap", lambda schema, message: edit(schema.name, message.data))
    code, out, err = run_cli("ingest", bad, "--drive-id", "c")
    assert code != 0 and err.count("\n") == 1 and "Traceback" not in err
    assert re.search(why, err), err
    assert not (tmp_path / "ws" / "shards" / "c" / "manifest.json").exists()


def test_unreadable_schema_and_garbage_message_name_the_topic(tmp_path, foxglove, cdr_drive):
    src, _ = cdr_drive
    log = foxglove.foxglove_copy(src, tmp_path / "fox.mcap")

    def garbage_tf(schema, message):
        return b"\xff\xff\xff\xff\x0f" + message.data if schema.name == "foxglove.FrameTransforms" else message.data

    bad = _rewrite(log, tmp_path / "g.mcap", garbage_tf)
    with pytest.raises(InputError, match=r"g.mcap: cannot deserialise foxglove.FrameTransforms on /tf_static at log "
                                         r"time \d+ ns .*the message or its schema is corrupt"):
        McapDriveLog(bad).index(CFG.source)

    dst = _rewrite(log, tmp_path / "s.mcap",
                   schema_data=lambda schema: b"\x0a\xff\xff" if schema.name == "foxglove.PointCloud" else schema.data)
    with pytest.raises(InputError, match=r"s.mcap: the protobuf schema 'foxglove.PointCloud' of topic /lidar/points is "
                                         r"unreadable .*schema record is corrupt"):
        McapDriveLog(dst).index(CFG.source)


def test_real_kitti_drive_in_foxglove_schemas_gives_the_cdr_shards(tmp_path, capsys, foxglove, kitti_drive):
    # the real KITTI recording through kitti2mcap (ROS 2 CDR), then re-encoded in Foxglove schemas with PNG
    # images: the same keyframes, stamps, pixels, depth images and poses
    cdr = fx.kitti2mcap_log(tmp_path / "kitti.mcap", kitti_drive, 16, capsys)
    fox = foxglove.foxglove_copy(cdr, tmp_path / "fox.mcap", as_png=True)
    cfg = build_config("tiny", None, [])
    a = list(iter_records(list_parts(ingest_log(cdr, tmp_path / "a", cfg, "k").shard_dir)))
    b = list(iter_records(list_parts(ingest_log(fox, tmp_path / "b", cfg, "k").shard_dir)))
    assert len(a) == len(b) >= 5 and [r.frame_index for r in a] == [r.frame_index for r in b]
    for x, y in zip(a, b, strict=True):
        assert x.stamp_ns == y.stamp_ns and x.lidar_stamp_ns == y.lidar_stamp_ns and y.source_width == 1242
        assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth_m, y.depth_m, equal_nan=True)
        assert np.array_equal(x.T_world_cam, y.T_world_cam)


def test_json_encoded_camera_channel_is_named_with_its_encoding(tmp_path, foxglove, cdr_drive, run_cli):
    src, _ = cdr_drive
    log = foxglove.foxglove_copy(src, tmp_path / "fox.mcap")
    dst = _rewrite(log, tmp_path / "json.mcap",
                   encoding=lambda channel: "json" if channel.topic == "/camera/image" else channel.message_encoding)
    code, out, err = run_cli("ingest", dst, "--drive-id", "j")
    assert code != 0 and err.count("\n") == 1 and "Traceback" not in err
    assert "json.mcap: topic /camera/image has message encoding 'json'; modalink reads ROS 2 CDR, ROS 1 and " \
           "protobuf (Foxglove schemas) MCAP channels" in err
