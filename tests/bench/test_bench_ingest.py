"""The ingest bench's drive: the same frames uncompressed and zstd, images and clouds in chunks of their own,
and a measurement that reports the reader's own byte count beside `cat`."""
from __future__ import annotations

from schemas.config import SourceConfig
from stages.bench.ingest import measure_log, write_bench_mcap
from stages.sources.mcap_reader import McapDriveLog


def test_bench_drive_layout_and_measurement(tmp_path):
    plain = write_bench_mcap(tmp_path / "p.mcap", 0.02, n_points=20_000)
    zstd = write_bench_mcap(tmp_path / "z.mcap", 0.02, n_points=20_000, compression="zstd")
    assert plain["frames"] == zstd["frames"] == 12
    log = McapDriveLog(tmp_path / "z.mcap")
    idx = log.index(SourceConfig())
    assert len(idx.camera) == len(idx.lidar) == 12
    heavy = {r.handle.ci for r in idx.camera + idx.lidar}
    per_chunk = [sum(len(e) for e in log._message_indexes()[ci].values()) for ci in sorted(heavy)]
    assert len(heavy) == 24 and per_chunk == [1] * 24 and {log.chunks[ci].compression for ci in heavy} == {"zstd"}
    log.close()
    fig = measure_log(tmp_path / "z.mcap", tmp_path)
    assert fig["keyframes"] == 3  # 1 m per frame: frames 0, 5 and 10
    assert 0.2 < fig["bytes_read_ratio"] < 0.4 and fig["bytes_read"] < fig["file_size_bytes"]
    assert fig["cat_wall_s"] > 0 and fig["keyframes_per_s"] > 0 and fig["peak_rss_mb"] > 50
