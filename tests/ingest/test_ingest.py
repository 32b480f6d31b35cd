"""Ingest end to end on tiny real logs (MCAP, ROS 1 bag, ROS 2 bag): keyframes, depth values, manifests,
no-op reruns, resume after an interruption, and the bad inputs that stop or skip."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import fixtures_logs as fx  # noqa: E402

from pipeline.config import build_config  # noqa: E402
from schemas.errors import InputError  # noqa: E402
from schemas.shard import MASK_MEASURED, SHARD_CONTRACT  # noqa: E402
from stages.ingest.run import ingest_log  # noqa: E402
from stages.ingest.swap import staging_dir  # noqa: E402
from stages.shards.reader import iter_records, list_parts  # noqa: E402
from tests.ingest.interrupt import interrupt_ingest  # noqa: E402

# Output at the source resolution (16 x 8) keeps depth values exact: no resize, crop only.
CFG = build_config("tiny", None, ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60"])


def _ingest(log: Path, tmp: Path, name: str = "d", **kw):
    return ingest_log(log, tmp / "shards" / name, CFG, name, **kw)


def test_mcap_keyframes_every_5m_with_exact_poses_and_depths(tmp_path):
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=23, speed_mps=10.0)  # 1 m per frame, 22 m
    res = _ingest(log, tmp_path)
    recs = list(iter_records(list_parts(res.shard_dir)))
    assert [r.frame_index for r in recs] == [0, 5, 10, 15, 20]
    assert [r.keyframe_index for r in recs] == [0, 1, 2, 3, 4]
    assert [round(r.travelled_m, 6) for r in recs] == [0.0, 5.0, 10.0, 15.0, 20.0]
    # T_world_cam = T_odom_base(t) . T_base_cam: x = 10 m/s * t + 0.5 m, z = 1.5 m, optical axes.
    for r in recs:
        t_s = (r.stamp_ns - fx.T0_NS) * 1e-9
        assert np.allclose(r.T_world_cam[:3, 3], [10.0 * t_s + 0.5, 0.0, 1.5], atol=1e-6)
        assert np.allclose(r.T_world_cam[:3, :3], fx.T_BASE_CAM[:3, :3], atol=1e-9)
        assert np.allclose(r.T_cam_lidar, np.linalg.inv(fx.T_BASE_CAM) @ fx.T_BASE_LIDAR, atol=1e-9)
    # Every measured depth is the LiDAR-frame range of one of that scan's points (2 mm storage unit).
    r = recs[2]
    ranges = np.linalg.norm(fx.expected_cloud(10).astype(np.float64), axis=1)
    measured = r.depth_m[r.mask == MASK_MEASURED]
    assert measured.size >= 5
    assert np.all(np.min(np.abs(measured[:, None] - ranges[None, :]), axis=1) < 0.0011)
    m = res.manifest
    assert m["counts"]["keyframes"] == 5 and m["counts"]["camera_frames"] == 23
    assert m["drive_length_m"] == pytest.approx(22.0, abs=1e-6)
    assert m["inputs"][0]["name"] == "d.mcap" and m["inputs"][0]["size"] == log.stat().st_size
    assert m["world_frame"] == "odom" and m["shard_schema_version"] == str(SHARD_CONTRACT)


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3", "ros2-mcap"])
def test_bags_give_the_same_shards_as_mcap(tmp_path, kind):
    ref = _ingest(fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=12), tmp_path, "ref")
    if kind == "ros1":
        log = fx.write_ros1_bag_drive(tmp_path / "d.bag", n_frames=12)
    else:
        log = fx.write_ros2_bag_drive(tmp_path / "bag2", n_frames=12, storage=kind.split("-")[1])
    res = _ingest(log, tmp_path, "other")
    a = list(iter_records(list_parts(ref.shard_dir)))
    b = list(iter_records(list_parts(res.shard_dir)))
    assert [r.frame_index for r in b] == [r.frame_index for r in a] == [0, 5, 10]
    for ra, rb in zip(a, b):
        assert np.array_equal(ra.rgb, rb.rgb) and np.array_equal(ra.depth_m, rb.depth_m)
        assert np.allclose(ra.T_world_cam, rb.T_world_cam, atol=1e-9)


def test_finished_rerun_is_a_byte_identical_noop(tmp_path):
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=12)
    first = _ingest(log, tmp_path)
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in first.shard_dir.iterdir()}
    again = _ingest(log, tmp_path)
    assert again.up_to_date and again.keyframes == 3
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in again.shard_dir.iterdir()} == before
    # The same log ingested into another workspace gives the same bytes (deterministic shards).
    other = ingest_log(log, tmp_path / "ws2" / "d", CFG, "d")
    assert sorted(p.name for p in other.shard_dir.iterdir()) == sorted(before)
    for name, (data, _) in before.items():
        assert (other.shard_dir / name).read_bytes() == data


def test_interrupted_run_resumes_to_identical_output(tmp_path):
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=31)  # keyframes at 0,5,...,30: 7
    clean = ingest_log(log, tmp_path / "clean" / "d", CFG, "d", rows_per_part=2)
    target = tmp_path / "resumed" / "d"
    interrupt_ingest(log, target, CFG, after_keyframes=5)
    assert not target.exists()  # nothing visible until the set is complete
    staged = staging_dir(target)
    assert sorted(p.name for p in staged.glob("part-*")) == ["part-00000.parquet", "part-00001.parquet"]
    seen = {"n": 0}
    res = ingest_log(log, target, CFG, "d", on_keyframe=lambda: seen.__setitem__("n", seen["n"] + 1), rows_per_part=2)
    assert seen["n"] == 3  # only keyframes 4..6 were decoded again
    assert res.keyframes == 7
    names = sorted(p.name for p in clean.shard_dir.glob("part-*"))
    assert names == sorted(p.name for p in target.glob("part-*"))
    for n in names:
        assert (clean.shard_dir / n).read_bytes() == (target / n).read_bytes()


def test_nan_cloud_is_a_counted_skip(tmp_path):
    log = fx.write_mcap_drive(tmp_path / "d.mcap", n_frames=16, nan_cloud_frames=(5,))
    res = _ingest(log, tmp_path)
    assert res.keyframes == 3  # keyframes 0, 5, 10, 15 planned; 5 skipped
    assert res.skipped["empty_cloud"] == 1
    assert any("empty or all-NaN LiDAR scan" in w for w in res.warnings)
    assert [r.frame_index for r in iter_records(list_parts(res.shard_dir))] == [0, 10, 15]


def test_drive_shorter_than_spacing_is_an_error(tmp_path):
    log = fx.write_mcap_drive(tmp_path / "short.mcap", n_frames=4)  # 3 m
    with pytest.raises(InputError, match=r"short.mcap: the drive is only 3.0 m long, shorter than the 5 m keyframe spacing"):
        _ingest(log, tmp_path)
    assert not (tmp_path / "shards" / "d" / "manifest.json").exists()


def test_cli_ingest_summary_and_bad_input(run_cli, tmp_path):
    log = fx.write_mcap_drive(tmp_path / "town.mcap", n_frames=12)
    code, out, err = run_cli("ingest", log, "--set", "fov.out_width=16", "--set", "fov.out_height=8",
                             "--set", "fov.lidar_max_elevation_deg=60")
    assert code == 0, err
    assert out.startswith("town: 3 keyframes, 11.0 m, skipped: none;")
    code, out, _ = run_cli("ingest", log, "--set", "fov.out_width=16", "--set", "fov.out_height=8",
                           "--set", "fov.lidar_max_elevation_deg=60")
    assert code == 0 and out.startswith("town: up to date (3 keyframes")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    code, out, err = run_cli("ingest", junk)
    assert code == 2 and err.count("\n") == 1 and err.startswith("modalink: error: ") and "junk.mcap" in err
    code, _, err = run_cli("ingest", tmp_path / "nope.mcap")
    assert code == 2 and "nope.mcap" in err and err.count("\n") == 1


def test_cli_ingest_names_each_log_with_its_own_drive_id(run_cli, tmp_path):
    small = ["--set", "fov.out_width=16", "--set", "fov.out_height=8", "--set", "fov.lidar_max_elevation_deg=60"]
    log = fx.write_mcap_drive(tmp_path / "town.mcap", n_frames=12)
    # The same log twice under two ids (as the demo ingests its map drive for the map and for training).
    code, out, err = run_cli("ingest", log, log, "--drive-id", "north", "--drive-id", "north_again", *small)
    assert code == 0, err
    lines = sorted(out.splitlines()[:2])
    assert lines[0].startswith("north: 3 keyframes, 11.0 m") and lines[1].startswith("north_again: 3 keyframes, 11.0 m")
    shards = tmp_path / "ws" / "shards"
    a = [r.depth_m for r in iter_records(list_parts(shards / "north"))]
    b = [r.depth_m for r in iter_records(list_parts(shards / "north_again"))]
    assert len(a) == len(b) == 3 and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert a[1].max() > 0
    code, _, err = run_cli("ingest", log, log, "--drive-id", "only_one", *small)
    assert code == 5 and err.count("\n") == 1  # a ConfigError
    assert "1 --drive-id for 2 logs: give one per log, in the logs' order" in err
