"""A short simulated drive goes through the real ingest: keyframes every 5 m as derived from its poses."""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from stages.simulate.drive import T_BASE_CAM, SimulateConfig, build_world, simulate_drive


def _expected_keyframes(world, spacing_m: float = 5.0) -> list[int]:
    T = world.T_world_base(world.camera_ns) @ T_BASE_CAM
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    travelled = np.concatenate([[0.0], np.cumsum(step)])
    keep, last = [0], 0.0
    for k in range(1, len(travelled)):
        if travelled[k] - last >= spacing_m:
            keep.append(k)
            last = travelled[k]
    return keep



@pytest.mark.parametrize("suffix", [".mcap", ".bag"])
def test_ingest_of_simulated_drive_gives_keyframes_every_5m(tmp_path, town0, suffix):
    from pipeline.config import preset
    from stages.ingest.run import ingest_log

    cfg = SimulateConfig(town=0, drive=1, seconds=6.0, width=160, height=48, azimuth_res_deg=1.0)
    log = tmp_path / f"sim{suffix}"
    s = simulate_drive(cfg, log, town=town0)
    world = build_world(cfg, town=town0)
    expected = _expected_keyframes(world)
    assert 30 < s.length_m < 50
    assert len(expected) == int(s.length_m // 5.0) + 1 or len(expected) == int(s.length_m // 5.0)
    r = ingest_log(log, tmp_path / "shards", preset("tiny"), "sim")
    assert r.keyframes == len(expected)
    table = pq.read_table(sorted((tmp_path / "shards").glob("part-*.parquet"))[0])
    stamps = table.column("stamp_ns").to_numpy()
    assert np.array_equal(stamps, world.camera_ns[expected])
    # ingest found our calibration: T_cam_lidar from /tf_static equals the mounting, K from CameraInfo
    T_cam_lidar = np.asarray(table.column("T_cam_lidar")[0].as_py()).reshape(4, 4)
    from stages.simulate.drive import T_BASE_LIDAR

    assert np.allclose(T_cam_lidar, np.linalg.inv(T_BASE_CAM) @ T_BASE_LIDAR, atol=1e-6)
    assert np.allclose(np.asarray(table.column("K_source")[0].as_py()).reshape(3, 3), world.camera.model.K)
