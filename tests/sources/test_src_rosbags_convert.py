"""Bags converted by rosbags-convert (ROS 1 -> ROS 2 in sqlite3 or MCAP storage, compressed or not, and
ROS 2 -> ROS 1) ingest into the shards of the bag they came from."""
from __future__ import annotations

from pathlib import Path

import fixtures_logs as fx
import numpy as np
import pytest

from pipeline.config import build_config
from stages.ingest.run import ingest_log
from stages.shards.reader import iter_records, list_parts

CFG = build_config("tiny", None, ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60"])


def _records(log: Path, out: Path):
    return list(iter_records(list_parts(ingest_log(log, out, CFG, "d").shard_dir)))


def _convert(src: Path, dst: Path, storage: str = "sqlite3", compress: str | None = None) -> Path:
    from rosbags.convert import convert

    # the same call the rosbags-convert command makes (ROS 2 bag version 9, message or file compression)
    convert([src], dst, storage, 9, compress, "file" if compress else "none", None, None, [], [], [], [])
    return dst


def _assert_same(a, b):
    assert len(a) == len(b) == 4 and [r.frame_index for r in a] == [r.frame_index for r in b] == [0, 5, 10, 15]
    for x, y in zip(a, b, strict=True):
        assert x.stamp_ns == y.stamp_ns and x.lidar_stamp_ns == y.lidar_stamp_ns
        assert np.array_equal(x.rgb, y.rgb) and np.array_equal(x.depth_m, y.depth_m, equal_nan=True)
        assert np.array_equal(x.T_world_cam, y.T_world_cam) and np.array_equal(x.K, y.K)


@pytest.mark.parametrize("storage,compress", [("sqlite3", None), ("mcap", None), ("sqlite3", "zstd"), ("mcap", "zstd")])
def test_ros1_bag_converted_to_ros2_gives_the_same_shards(tmp_path, storage, compress):
    bag = fx.write_ros1_bag_drive(tmp_path / "d.bag", n_frames=16)
    ros2 = _convert(bag, tmp_path / "ros2", storage, compress)
    _assert_same(_records(bag, tmp_path / "a"), _records(ros2, tmp_path / "b"))


def test_ros2_bag_converted_to_ros1_gives_the_same_shards(tmp_path):
    ros2 = fx.write_ros2_bag_drive(tmp_path / "ros2", n_frames=16)
    bag = _convert(ros2, tmp_path / "d.bag")
    _assert_same(_records(ros2, tmp_path / "a"), _records(bag, tmp_path / "b"))
