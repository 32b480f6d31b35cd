"""build-map and localize with --executor ray (2 encoder actors) give the same map files and poses as local."""
from __future__ import annotations

import shutil

import pyarrow.parquet as pq
import pytest

from stages.io.atomic import sha256_file
from tests.index.map_fixtures import tiny_model, write_drive
from tests.localize.query_log import write_query_mcap

FOV = {"out_width": 320, "out_height": 64, "lidar_max_elevation_deg": 60.0}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("mapex")
    ws = root / "local"
    write_drive(ws / "shards", "d0", list(range(21)), world_frame="odom", fov=FOV)  # 21: a ragged last batch
    tiny_model(ws / "models" / "m0" / "model.pt", seed=0)
    shutil.copytree(ws, root / "ray")
    return root, write_query_mcap(root / "q1.mcap", list(range(21)))


def test_build_map_and_localize_ray_equal_local(env, run_cli, ray_ex):
    root, log = env
    for name, extra in [("local", []), ("ray", ["--executor", "ray", "--workers", "2"])]:
        code, out, err = run_cli("build-map", "--workspace", root / name, "--model", "m0", *extra)
        assert code == 0, err
        assert "map default v0001: 21 keyframes x 2 views (0, 180 deg) from 1 drive(s), flat index, model m0" in out
        code, out, err = run_cli("localize", log, "--workspace", root / name, "--out", root / f"{name}.parquet", *extra)
        assert code == 0, err
    v_local, v_ray = root / "local/maps/default/v0001", root / "ray/maps/default/v0001"
    files = sorted(p.name for p in v_local.iterdir() if p.name != "manifest.json")
    assert files == sorted(p.name for p in v_ray.iterdir() if p.name != "manifest.json") and files
    for f in files:
        assert sha256_file(v_local / f) == sha256_file(v_ray / f), f
    t_local, t_ray = pq.read_table(root / "local.parquet"), pq.read_table(root / "ray.parquet")
    assert t_local.num_rows == 21
    assert t_local.column("match_keyframe_index").to_pylist() == list(range(21))
    assert t_local.drop_columns([]).equals(t_ray)
