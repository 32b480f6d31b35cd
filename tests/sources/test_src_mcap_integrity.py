"""MCAP ingest reads keyframes at keyframe cost and verifies what it uses: corrupted chunks that hold a used
message stop ingest with one clear line and no shard set; the shards equal those of a full header read."""
from __future__ import annotations

import json
import re
from pathlib import Path

import fixtures_logs as fx
import numpy as np
import pytest

from pipeline.config import build_config
from schemas.errors import InputError
from stages.ingest.run import ingest_log
from stages.shards.reader import iter_records, list_parts
from stages.sources.mcap_reader import McapDriveLog
from stages.sources.records import PlannedStampMismatch
from stages.sources.mcap_verify import verify_mcap

CFG = build_config("tiny", None, ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60"])
HEADER = build_config("tiny", None, ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60",
                                     "source.heavy_stamps=header"])


def _drive(tmp: Path, compression: str, name: str = "d.mcap", **kw) -> Path:
    kw.setdefault("heavy_chunks", True)
    return fx.write_mcap_drive(tmp / name, n_frames=16, compression=compression, **kw)  # keyframes 0, 5, 10, 15


def _chunk_of(path: Path, role: str, frame: int):
    """(chunk index record, log time) of the chunk holding frame ``frame`` of role 'camera' or 'lidar'."""
    log = McapDriveLog(path)
    try:
        ref = getattr(log.index(CFG.source), role)[frame]
        return log.chunks[ref.handle.ci], ref.handle.log_time
    finally:
        log.close()


def _damage(path: Path, chunk) -> None:
    """Invert the last 64 bytes of a chunk record: the end of its (only) image or cloud."""
    data = bytearray(path.read_bytes())
    end = chunk.chunk_start_offset + chunk.chunk_length
    data[end - 64:end] = bytes(b ^ 0xFF for b in data[end - 64:end])
    path.write_bytes(bytes(data))


def _records(shard_dir: Path):
    return list(iter_records(list_parts(shard_dir)))


@pytest.mark.parametrize("compression", ["none", "zstd"])
@pytest.mark.parametrize("role,topic", [("camera", fx.CAMERA_TOPIC), ("lidar", fx.LIDAR_TOPIC)])
def test_corrupt_keyframe_chunk_stops_ingest_with_one_clear_line(tmp_path, compression, role, topic):
    log = _drive(tmp_path, compression)
    chunk, log_time = _chunk_of(log, role, 5)  # frame 5 is the second keyframe
    _damage(log, chunk)
    out = tmp_path / "shards" / "d"
    with pytest.raises(InputError, match=rf"^d.mcap: (CRC mismatch in|undecodable) the MCAP chunk at offset "
                                         rf"{chunk.chunk_start_offset} \(holding {topic} at log time {log_time} ns\)"
                                         r"( \(\w+\))?: the file is corrupt; re-record it or repair it with "
                                         r"`mcap recover d.mcap -o fixed.mcap`$"):
        ingest_log(log, out, CFG, "d")
    assert not (out / "manifest.json").exists()  # no visible shard set


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_corruption_in_an_unused_chunk_passes_and_verify_finds_it(tmp_path, compression):
    clean = _records(ingest_log(_drive(tmp_path, compression, "clean.mcap"), tmp_path / "c", CFG, "d").shard_dir)
    log = _drive(tmp_path, compression)
    chunk, _ = _chunk_of(log, "camera", 7)  # frame 7 is no keyframe
    _damage(log, chunk)
    got = _records(ingest_log(log, tmp_path / "s", CFG, "d").shard_dir)
    assert [r.frame_index for r in got] == [r.frame_index for r in clean] == [0, 5, 10, 15]
    with pytest.raises(InputError, match=rf"d.mcap: (MCAP chunk CRC mismatch|undecodable MCAP chunk \(\w+\)) at "
                                         rf"offset {chunk.chunk_start_offset}: the file is corrupt"):
        verify_mcap(log)


def test_chunk_holding_poses_is_checked_though_no_keyframe_lives_there(tmp_path):
    # 1 kB chunks: odometry shares chunks with images and clouds, so every chunk holds a used pose
    log = _drive(tmp_path, "none", heavy_chunks=False, chunk_size=1000)
    chunk, _ = _chunk_of(log, "camera", 7)
    _damage(log, chunk)
    with pytest.raises(InputError, match=rf"d.mcap: CRC mismatch in the MCAP chunk at offset {chunk.chunk_start_offset} "
                                         rf"\(holding {fx.ODOM_TOPIC} at log time \d+ ns\)"):
        ingest_log(log, tmp_path / "s", CFG, "d")


def test_file_without_crcs_is_said_once(tmp_path):
    res = ingest_log(_drive(tmp_path, "zstd", crcs=False), tmp_path / "s", CFG, "d")
    assert res.keyframes == 4
    no_crc = [w for w in res.warnings if "without a CRC" in w]
    assert len(no_crc) == 1 and no_crc[0].endswith("MCAP chunk(s) read were written without a CRC: their data "
                                                   "cannot be verified (`modalink ingest --verify` checks what the file has)")
    check = verify_mcap(tmp_path / "d.mcap")
    assert check.chunks_crc_checked == 0 and check.chunks_without_crc == check.chunks > 30


@pytest.mark.parametrize("layout", [{"compression": "zstd"}, {"compression": "lz4"},
                                    {"compression": "zstd", "heavy_chunks": False, "chunk_size": 3000}])
def test_shards_equal_a_full_header_read(tmp_path, layout):
    log = _drive(tmp_path, **layout)
    fast = ingest_log(log, tmp_path / "a", CFG, "d")
    full = ingest_log(log, tmp_path / "b", HEADER, "d")
    plain = ingest_log(_drive(tmp_path, "none", "plain.mcap"), tmp_path / "c", CFG, "d")
    a, b, c = (_records(r.shard_dir) for r in (fast, full, plain))
    assert [r.frame_index for r in a] == [0, 5, 10, 15]
    for x, y, z in zip(a, b, c, strict=True):
        assert x.stamp_ns == y.stamp_ns == z.stamp_ns and x.lidar_stamp_ns == y.lidar_stamp_ns == z.lidar_stamp_ns
        for field in ("rgb", "depth_m", "T_world_cam", "T_world_lidar"):
            assert np.array_equal(getattr(x, field), getattr(y, field))
            assert np.array_equal(getattr(x, field), getattr(z, field))
    assert fast.bytes_read < full.bytes_read or not layout.get("heavy_chunks", True)


def test_log_time_offset_that_changes_is_caught_when_the_keyframe_is_read_and_planned_again(tmp_path):
    msgs = fx.drive_messages(n_frames=16)
    frame5 = fx.T0_NS + 5 * 100_000_000
    # image 5 logged 7 ns after its stamp, the others 3 ns: its log time plans it at the wrong stamp
    msgs = [(t, mt, lt + 4 if t == fx.CAMERA_TOPIC and lt == frame5 + 3 else lt, m) for t, mt, lt, m in msgs]
    log = fx.write_messages_mcap(tmp_path / "drift.mcap", msgs, compression="zstd", heavy_chunks=True)
    mismatch = (rf"drift.mcap: {fx.CAMERA_TOPIC} at log time {frame5 + 7} ns has header stamp {frame5} ns, not the "
                rf"{frame5 + 4} ns its log time gave in planning \(this log's log-time-to-stamp offset is not constant\)")
    # The reader catches it where the keyframe is read ...
    reader = McapDriveLog(log)
    try:
        index = reader.index(CFG.source)
        with pytest.raises(PlannedStampMismatch, match=mismatch + r"; run again with --set source.heavy_stamps=header"):
            list(reader.read_images([index.camera[5]]))
    finally:
        reader.close()
    # ... and ingest plans the log again from the headers: the shards of a full header read, one warning line.
    # One keyframe a part, so the first plan has written a part before it meets frame 5: it is discarded.
    res = ingest_log(log, tmp_path / "s", CFG, "d", rows_per_part=1)
    full = ingest_log(log, tmp_path / "h", HEADER, "d", rows_per_part=1)
    got, want = _records(res.shard_dir), _records(full.shard_dir)
    assert [r.frame_index for r in got] == [0, 5, 10, 15] and got[1].stamp_ns == frame5
    for x, y in zip(got, want, strict=True):
        assert x.stamp_ns == y.stamp_ns and np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth_m, y.depth_m)
        assert np.array_equal(x.T_world_cam, y.T_world_cam)
    assert [p.name for p in list_parts(res.shard_dir)] == [f"part-0000{i}.parquet" for i in range(4)]
    [warning] = res.warnings
    assert re.match(r"planned again from the message headers \(every image and cloud chunk decompressed\): " + mismatch,
                    warning)
    assert res.bytes_read > 0 and ingest_log(log, tmp_path / "s", CFG, "d", rows_per_part=1).up_to_date


def test_verify_reads_every_record(tmp_path):
    log = _drive(tmp_path, "zstd")
    check = verify_mcap(log)
    assert check.bytes_read == log.stat().st_size
    assert check.messages == 16 + 16 + 34 + 2 and check.chunks_crc_checked == check.chunks
    assert check.summary_crc_checked


def test_cli_verify_and_crc_error_line(tmp_path, run_cli):
    log = _drive(tmp_path, "zstd")
    code, out, err = run_cli("ingest", log, "--verify", "--preset", "tiny", "--set", "fov.out_width=16",
                             "--set", "fov.out_height=8", "--set", "fov.lidar_max_elevation_deg=60")
    assert code == 0, err
    assert "d.mcap: verified " in out + err and "4 keyframes" in out + err
    chunk, log_time = _chunk_of(log, "lidar", 10)
    _damage(log, chunk)
    code, out, err = run_cli("ingest", log, "--drive-id", "e", "--preset", "tiny")
    assert code != 0 and "Traceback" not in err
    assert err.count("\n") == 1 and f"at offset {chunk.chunk_start_offset} (holding {fx.LIDAR_TOPIC} at log time " \
                                   f"{log_time} ns)" in err
    assert not (tmp_path / "ws" / "shards" / "e" / "manifest.json").exists()
    code, out, err = run_cli("ingest", log, "--verify", "--drive-id", "f")
    assert code != 0 and f"at offset {chunk.chunk_start_offset}: the file is corrupt" in err


def test_kitti2mcap_recording_reads_at_keyframe_cost_with_full_read_shards(tmp_path, capsys, kitti_drive):
    log = fx.kitti2mcap_log(tmp_path / "kitti.mcap", kitti_drive, 12, capsys)
    cfg = build_config("tiny", None, [])
    header = build_config("tiny", None, ["source.heavy_stamps=header"])
    fast = ingest_log(log, tmp_path / "a", cfg, "k")
    full = ingest_log(log, tmp_path / "b", header, "k")
    a, b = _records(fast.shard_dir), _records(full.shard_dir)
    assert len(a) == len(b) >= 3 and [r.frame_index for r in a] == [r.frame_index for r in b]
    for x, y in zip(a, b, strict=True):
        assert x.stamp_ns == y.stamp_ns and x.lidar_stamp_ns == y.lidar_stamp_ns
        assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth_m, y.depth_m)
        assert np.array_equal(x.T_world_cam, y.T_world_cam) and x.source_width == 1242
    # kitti2mcap puts /tf in the image chunks: every image chunk is read for its pose, clouds only for keyframes
    assert fast.bytes_read < 0.9 * log.stat().st_size < full.bytes_read
    assert json.loads((fast.shard_dir / "manifest.json").read_text())["pose_source"] == "/tf"


def test_kitti2mcap_images_are_the_kitti_folders_pixels(tmp_path, capsys, kitti_drive):
    # kitti2mcap puts KITTI's rectified images on image_raw with D = 0, K = P[:3, :3] and R = R_rect_02 (a
    # 0.9 deg rotation): they are used as read, as the folder reader uses them (turning them by R moved the
    # source pixels up to 11.6 px and left RGB and depth apart)
    log = fx.kitti2mcap_log(tmp_path / "kitti.mcap", kitti_drive, 12, capsys)
    cfg = build_config("tiny", None, [])
    mcap = {r.stamp_ns: r for r in _records(ingest_log(log, tmp_path / "a", cfg, "k").shard_dir)}
    folder = {r.stamp_ns: r for r in _records(ingest_log(kitti_drive, tmp_path / "b", cfg, "f").shard_dir)}
    common = sorted(set(mcap) & set(folder))
    assert len(common) == len(mcap) >= 3
    for s in common:
        assert np.array_equal(mcap[s].rgb, folder[s].rgb), s
        np.testing.assert_allclose(mcap[s].K_source, folder[s].K_source, rtol=1e-9)


def test_drifting_log_time_offset_falls_back_to_header_stamps(tmp_path):
    # clouds logged 5 ns + k us after their stamps; 600-byte chunks leave most clouds in chunks of their own
    msgs = [(t, mt, lt + ((lt - fx.T0_NS) // 100_000_000) * 1000 if t == fx.LIDAR_TOPIC else lt, m)
            for t, mt, lt, m in fx.drive_messages(n_frames=10)]
    path = fx.write_messages_mcap(tmp_path / "drift.mcap", sorted(msgs, key=lambda m: m[2]), compression="zstd",
                                  chunk_size=600)
    log = McapDriveLog(path)
    idx = log.index(CFG.source)
    assert [r.stamp_ns - fx.T0_NS for r in idx.lidar] == [k * 100_000_000 for k in range(10)]
    assert not any(r.handle.estimated for r in idx.lidar)
    log.close()


def test_verify_names_a_message_index_that_points_at_no_message(tmp_path):
    log = _drive(tmp_path, "none")
    m = McapDriveLog(log)
    c = m.chunks[3]
    at = c.chunk_start_offset + c.chunk_length  # the chunk's first message index record
    m.close()
    data = bytearray(log.read_bytes())
    data[at + 9 + 2 + 4] ^= 0x01  # its first entry's log time
    log.write_bytes(bytes(data))
    with pytest.raises(InputError, match=rf"d.mcap: message index of channel \d+ points at no such message \(log time "
                                         rf"\d+ ns, chunk offset \d+\) at offset {at}: the file is corrupt"):
        verify_mcap(log)
