"""Simulated drive with /gps/fix -> ingest -> a georeferenced map -> localize with the prior on by default:
the track, the fit and the fixes in the map frame agree with the simulator's ground truth."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stages.simulate.drive")

from stages.index.loaded import open_map  # noqa: E402
from stages.index.store import resolve  # noqa: E402
from stages.localize.poses_io import read_poses  # noqa: E402
from tests.index.map_fixtures import tiny_model  # noqa: E402


def test_simulated_gnss_georeferences_the_map_and_gates_the_queries(tmp_path, run_cli):
    log, ws = tmp_path / "sim0.mcap", tmp_path / "ws"
    code, out, err = run_cli("simulate", "--town", "0", "--drive", "0", "--seconds", "6", "--rate", "2", "--width", "320",
                             "--height", "100", "--no-shadows", "--gnss-noise-m", "5", "--out", str(log))
    assert code == 0, err
    code, out, err = run_cli("ingest", str(log), "--workspace", str(ws), "--preset", "tiny")
    assert code == 0, err
    track = json.loads((ws / "shards" / "sim0" / "manifest.json").read_text())["gnss_track"]
    assert track["source"] == "/gps/fix" and track["world_frame"] == "map" and len(track["x"]) >= 8
    tiny_model(ws / "models" / "m0" / "model.pt")
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--model", "m0")
    assert code == 0, err
    geo = open_map(resolve(ws / "maps", None)[0]).manifest.georef
    # the slow bias is nearly constant over 6 s: the fit absorbs it; what is left is the white noise and jumps
    assert geo["georeferenced"] and geo["rms_m"] < 5.0 and abs(geo["yaw_deg"]) < 10.0  # map x = East
    code, out, err = run_cli("maps", "show", "--workspace", str(ws), "default")
    assert code == 0 and "fit RMS" in out
    poses = tmp_path / "p.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(poses))
    assert code == 0, err
    t = read_poses(poses)
    assert all(t.column("prior_used").to_pylist())
    gnss_err = np.asarray(t.column("gnss_error_m").to_pylist(), float)
    assert 0.05 < np.median(gnss_err) < 5.0  # the fix in the map frame lands on the car
    assert t.column("prior_radius_m").to_pylist() == pytest.approx([50.0] * t.num_rows)
