"""Round trips: tiny logs written with the real writers (mcap, rosbags) read back with exact numbers."""
from __future__ import annotations

import numpy as np
import pytest
from mcap.writer import IndexType

from fixtures_logs import (K_DEFAULT, T0_NS, T_BASE_CAM, T_BASE_LIDAR, expected_cloud, expected_image,
                           drive_messages, write_mcap_drive, write_messages_ros1_mcap, write_ros1_bag_drive,
                           write_ros2_bag_drive)
from schemas.config import SourceConfig
from stages.sources.mcap_reader import McapDriveLog
from stages.sources.open import drive_id_for, open_log

WRITERS = {
    "mcap": lambda d: write_mcap_drive(d / "town0_drive1.mcap", n_frames=12),
    "mcap_zstd": lambda d: write_mcap_drive(d / "z.mcap", n_frames=12, compression="zstd", chunk_size=2000),
    "mcap_small_chunks": lambda d: write_mcap_drive(d / "s.mcap", n_frames=12, chunk_size=1500),
    "mcap_no_summary": lambda d: write_mcap_drive(d / "n.mcap", n_frames=12, index=False),
    # message indexes are optional (the C++ writer's noMessageIndex, Go's SkipMessageIndexing): chunks are
    # indexed from their records
    "mcap_no_message_index": lambda d: write_mcap_drive(
        d / "mi.mcap", n_frames=12, compression="zstd", chunk_size=1500,
        writer_options={"index_types": IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA}),
    # a summary that does not repeat the channels: read as a stream
    "mcap_summary_without_channels": lambda d: write_mcap_drive(
        d / "nc.mcap", n_frames=12, writer_options={"repeat_channels": False, "repeat_schemas": False}),
    "mcap_ros1": lambda d: write_messages_ros1_mcap(d / "r1.mcap", drive_messages(ros1=True, n_frames=12)),
    "ros1": lambda d: write_ros1_bag_drive(d / "drive.bag", n_frames=12),
    "ros2_sqlite3": lambda d: write_ros2_bag_drive(d / "bag_sqlite", n_frames=12, storage="sqlite3"),
    "ros2_mcap": lambda d: write_ros2_bag_drive(d / "bag_mcap", n_frames=12, storage="mcap"),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_roundtrip_exact(kind, tmp_path):
    path = WRITERS[kind](tmp_path)
    log = open_log(path)
    try:
        counts = {t.topic: t.count for t in log.topics()}
        assert counts == {"/camera/camera_info": 1, "/camera/image_raw": 12, "/lidar/points": 12, "/odom": 26,
                          "/tf_static": 1}
        idx = log.index(SourceConfig())
        assert idx.camera_topic == "/camera/image_raw" and idx.lidar_topic == "/lidar/points"
        assert [r.stamp_ns - T0_NS for r in idx.camera] == [k * 100_000_000 for k in range(12)]
        assert [r.index for r in idx.lidar] == list(range(12))
        np.testing.assert_allclose(idx.camera_calibration.K, K_DEFAULT)
        assert (idx.camera_calibration.width, idx.camera_calibration.height) == (16, 8)
        np.testing.assert_allclose(idx.T_body_cam, T_BASE_CAM, atol=1e-12)
        np.testing.assert_allclose(idx.T_cam_lidar, np.linalg.inv(T_BASE_CAM) @ T_BASE_LIDAR, atol=1e-12)
        assert idx.calibration_source == "/tf_static"
        p = idx.poses
        assert (p.world_frame, p.body_frame, p.source) == ("odom", "base_link", "/odom")
        assert p.stamps_ns.size == 26
        np.testing.assert_allclose(p.T_world_body[:, 0, 3], 10.0 * (p.stamps_ns - T0_NS) * 1e-9, atol=1e-9)
        # rosbags writes MCAP chunks without CRCs: said once
        no_crc = [f"{n} MCAP chunk(s) read were written without a CRC: their data cannot be verified "
                  "(`modalink ingest --verify` checks what the file has)" for n in range(1, 99)]
        assert idx.skipped == {} and (idx.warnings == [] if kind != "ros2_mcap" else idx.warnings[0] in no_crc)
        picked = idx.camera[1::5]
        got = list(log.read_images(picked))
        assert [r.index for r, _ in got] == [1, 6, 11]
        for r, rgb in got:
            np.testing.assert_array_equal(rgb, expected_image(r.index))
        clouds = list(log.read_clouds(idx.lidar[::4]))
        assert [r.index for r, _ in clouds] == [0, 4, 8]
        for r, xyz in clouds:
            np.testing.assert_array_equal(xyz, expected_cloud(r.index))
        assert log.bytes_read() > 0
    finally:
        log.close()


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_interleaved_image_and_cloud_reads(kind, tmp_path):
    """Ingest zips read_images and read_clouds: the two generators must not disturb each other."""
    log = open_log(WRITERS[kind](tmp_path))
    idx = log.index(SourceConfig())
    pairs = list(zip(log.read_images(idx.camera[::3]), log.read_clouds(idx.lidar[::3])))
    assert [(a.index, b.index) for (a, _), (b, _) in pairs] == [(0, 0), (3, 3), (6, 6), (9, 9)]
    for (a, rgb), (b, xyz) in pairs:
        np.testing.assert_array_equal(rgb, expected_image(a.index))
        np.testing.assert_array_equal(xyz, expected_cloud(b.index))
    log.close()


def test_drive_ids(tmp_path):
    assert drive_id_for(tmp_path / "town0_drive1.mcap") == "town0_drive1"
    d = tmp_path / "2011_09_26_drive_0013_sync"
    d.mkdir()
    assert drive_id_for(d) == "2011_09_26_drive_0013_sync"
    assert drive_id_for(tmp_path / "my drive (1).bag") == "my_drive_1"


def test_need_lidar_false_and_no_pose(tmp_path):
    path = write_mcap_drive(tmp_path / "cam_only.mcap", n_frames=4, lidar_topics=(), with_odom=False)
    log = open_log(path)
    idx = log.index(SourceConfig(), need_lidar=False)
    assert len(idx.camera) == 4 and idx.lidar == [] and idx.poses is None and idx.T_cam_lidar is None
    assert idx.T_body_cam is None
    log.close()


def test_nan_cloud_reads_as_empty(tmp_path):
    path = write_mcap_drive(tmp_path / "nan.mcap", n_frames=3, nan_cloud_frames=(1,))
    log = open_log(path)
    idx = log.index(SourceConfig())
    shapes = [xyz.shape for _, xyz in log.read_clouds(idx.lidar)]
    assert shapes == [(40, 3), (0, 3), (40, 3)]
    log.close()


def test_duplicate_stamps_dropped_counted_warned(tmp_path):
    path = write_mcap_drive(tmp_path / "dup.mcap", n_frames=5, duplicate_camera_frames=(1, 3))
    log = open_log(path)
    idx = log.index(SourceConfig())
    assert len(idx.camera) == 5 and idx.skipped == {"camera_duplicate_stamp": 2}
    assert idx.warnings == ["/camera/image_raw: 2 message(s) with a duplicate stamp dropped"]
    log.close()


@pytest.mark.parametrize("compression,index_share", [("none", 0.03), ("zstd", 0.06)])
def test_mcap_bytes_read_far_below_file_when_one_in_five(tmp_path, monkeypatch, compression, index_share):
    # ~128 kB per frame (57.6 kB image + 64 kB cloud), images and clouds in chunks of their own
    path = write_mcap_drive(tmp_path / "big.mcap", n_frames=40, width=160, height=120, n_points=4000,
                            compression=compression, heavy_chunks=True)
    size = path.stat().st_size
    import stages.sources.mcap_reader as mr

    loads = []
    real = mr.get_chunk_data_stream
    monkeypatch.setattr(mr, "get_chunk_data_stream", lambda c, **kw: (loads.append(c.message_start_time), real(c, **kw))[1])
    log = McapDriveLog(path)
    idx = log.index(SourceConfig())
    after_index = log.bytes_read()
    assert after_index < index_share * size, (after_index, size)
    imgs = log.read_images(idx.camera[::5])
    clouds = log.read_clouds(idx.lidar[::5])
    pairs = list(zip(imgs, clouds))  # read interleaved, as ingest does
    assert len(pairs) == 8
    np.testing.assert_array_equal(pairs[3][0][1], expected_image(15, 160, 120))
    np.testing.assert_array_equal(pairs[3][1][1], expected_cloud(15, 4000))
    assert log.bytes_read() <= 0.25 * size, (log.bytes_read(), size)
    assert len(loads) == len(set(loads)), "a chunk was decompressed twice"
    log.close()


def test_mcap_every_frame_read_costs_about_the_file(tmp_path):
    path = write_mcap_drive(tmp_path / "all.mcap", n_frames=20, width=160, height=120, n_points=4000,
                            compression="zstd", heavy_chunks=True)
    log = McapDriveLog(path)
    idx = log.index(SourceConfig())
    got = list(zip(log.read_images(idx.camera), log.read_clouds(idx.lidar)))
    assert len(got) == 20
    assert log.bytes_read() <= 1.05 * path.stat().st_size, (log.bytes_read(), path.stat().st_size)
    log.close()


def test_ros2_mcap_bag_uses_the_indexed_mcap_reader(tmp_path):
    bag = write_ros2_bag_drive(tmp_path / "r2_drive", n_frames=3, storage="mcap")
    log = open_log(bag)
    assert isinstance(log, McapDriveLog) and log.drive_id == "r2_drive"
    sq = open_log(write_ros2_bag_drive(tmp_path / "r2_sql", n_frames=3, storage="sqlite3"))
    assert type(sq).__name__ == "RosbagDriveLog" and sq.drive_id == "r2_sql"
    log.close()
    sq.close()
