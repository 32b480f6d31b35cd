"""Ingest reads MCAP keyframes ahead on a thread of its own: same items in the same order, errors in place,
a bounded look-ahead, a producer that stops when closed, and shards identical to reading inline."""
from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import fixtures_logs as fx  # noqa: E402

from pipeline.config import build_config  # noqa: E402
from stages.ingest.prefetch import Prefetch  # noqa: E402
from stages.ingest.run import ingest_log  # noqa: E402
from stages.shards.reader import iter_records, list_parts  # noqa: E402
from stages.sources.mcap_reader import McapDriveLog  # noqa: E402

CFG = build_config("tiny", None, ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60"])


def test_items_come_in_order_and_a_source_error_is_raised_at_its_place():
    def source():
        yield from range(5)
        raise ValueError("frame 5 is bad")

    got = []
    with pytest.raises(ValueError, match="frame 5 is bad"):
        for item in Prefetch(source(), depth=2):
            got.append(item)
    assert got == [0, 1, 2, 3, 4]
    assert list(Prefetch(iter(range(100)), depth=3)) == list(range(100))


def test_look_ahead_is_bounded_and_close_stops_the_producer():
    produced, closed = [], threading.Event()

    def source():
        try:
            for i in range(1000):
                produced.append(i)
                yield i
        finally:
            closed.set()

    p = Prefetch(source(), depth=3)
    assert next(p) == 0 and next(p) == 1
    time.sleep(0.3)  # let the producer run as far ahead as it may
    # 2 taken + 3 queued + at most 1 waiting to be put.
    assert len(produced) <= 6
    p.close()
    assert closed.is_set() and not p._thread.is_alive()
    assert len(produced) <= 7
    with pytest.raises(StopIteration):
        next(p)
    p.close()  # idempotent


def test_ingest_with_read_ahead_equals_inline_reading(tmp_path, monkeypatch):
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=23, compression="zstd", heavy_chunks=True)
    threads: set[str] = set()
    chunk = McapDriveLog._chunk

    def spy(self, *a, **k):
        threads.add(threading.current_thread().name)
        return chunk(self, *a, **k)

    monkeypatch.setattr(McapDriveLog, "_chunk", spy)
    ahead = ingest_log(log, tmp_path / "a" / "d", CFG, "d")
    assert "ingest-read" in threads  # the keyframe chunks were read on the prefetch thread
    monkeypatch.setattr(McapDriveLog, "reads_off_thread", False)
    threads.clear()
    inline = ingest_log(log, tmp_path / "b" / "d", CFG, "d")
    assert threads == {threading.current_thread().name}
    a = list(iter_records(list_parts(ahead.shard_dir)))
    b = list(iter_records(list_parts(inline.shard_dir)))
    assert [r.frame_index for r in a] == [r.frame_index for r in b] == [0, 5, 10, 15, 20]
    for ra, rb in zip(a, b):
        assert np.array_equal(ra.rgb, rb.rgb) and np.array_equal(ra.depth_m, rb.depth_m)
        assert np.array_equal(ra.mask, rb.mask) and np.array_equal(ra.scan_xyz, rb.scan_xyz)
        assert np.array_equal(ra.T_world_cam, rb.T_world_cam) and ra.stamp_ns == rb.stamp_ns
    assert ahead.bytes_read == inline.bytes_read
