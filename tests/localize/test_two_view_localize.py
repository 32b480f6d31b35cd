"""localize and evaluate against a map with a 180 deg view per keyframe (map contract 2.0 rows): a drive
against the mapped direction matches the back views at decreasing keyframe indices, with its heading."""
from __future__ import annotations

import json

import numpy as np
import pytest

from stages.encoder.api import load_encoder
from stages.localize.poses_io import poses_metadata, read_poses
from tests.index.map_fixtures import place_depth, tiny_model, write_drive
from tests.localize.query_log import write_query_mcap
from tests.localize.test_localize import FOV
from tests.localize.view_maps import add_back_views

N = 12
BACK = 100  # keyframe k's back view shows place 100 + k


@pytest.fixture(scope="module")
def two_view(tmp_path_factory):
    from pipeline.cli import main

    root = tmp_path_factory.mktemp("views")
    ws = root / "ws"
    write_drive(ws / "shards", "d0", list(range(N)), world_frame="odom", fov=FOV)
    model = tiny_model(ws / "models" / "m0" / "model.pt", seed=0)
    assert main(["build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0"]) == 0
    version = add_back_views(ws / "maps" / "default" / "v0001", load_encoder(model),
                             [place_depth(BACK + k) for k in range(N)])
    assert version == "v0002"
    # the real cameras' rows alone (build-map may render more views by default): a one-view map
    assert add_back_views(ws / "maps" / "default" / "v0001", None, None, tag="one-view") == "v0003"
    forward = write_query_mcap(root / "fwd.mcap", list(range(N)))
    backward = write_query_mcap(root / "rev.mcap", [BACK + k for k in reversed(range(N))], reverse=True)
    return root, ws, forward, backward


@pytest.mark.parametrize("sequence", ["0", "auto"])
def test_reversed_drive_matches_the_back_views_with_its_heading(two_view, run_cli, sequence):
    root, ws, _fwd, rev = two_view
    out = root / f"rev-{sequence}.parquet"
    code, _stdout, err = run_cli("localize", str(rev), "--workspace", str(ws), "--map", "default@v0002", "--out", str(out),
                                  "--sequence", sequence)
    assert code == 0, err
    t = read_poses(out)
    assert t.column("match_keyframe_index").to_pylist() == list(reversed(range(N)))  # decreasing keyframe index
    assert set(t.column("view_yaw_deg").to_pylist()) == {180.0}
    np.testing.assert_allclose(np.abs(t.column("heading_deg").to_pylist()), 180.0, atol=1e-6)
    np.testing.assert_allclose(t.column("heading_error_deg").to_pylist(), 0.0, atol=1e-6)
    np.testing.assert_allclose(t.column("gt_heading_to_map_deg").to_pylist(), 180.0, atol=1e-6)
    if sequence == "auto":  # smoothed: each image's own match beside the smoother's, the same back views
        assert set(t.column("image_view_yaw_deg").to_pylist()) == {180.0}
        np.testing.assert_allclose(t.column("image_heading_error_deg").to_pylist(), 0.0, atol=1e-6)
    else:
        assert t.column("image_view_yaw_deg").null_count == N
    # the estimate is the back view's pose: camera looking along -x (optical z = -x)
    np.testing.assert_allclose(t.column("error_m").to_pylist(), np.hypot(0.5, 1.5), atol=1e-6)
    code, _stdout, err = run_cli("evaluate", str(out), "--out", str(root / f"ev-{sequence}"))
    assert code == 0, err
    h = json.loads((root / f"ev-{sequence}" / "metrics.json").read_text())["protocols"]["revisit"]["heading"]
    assert h["splits"]["opposite"]["evaluable"] == N and h["splits"]["opposite"]["recall@1"] == 1.0
    assert h["splits"]["opposite"]["heading_correct"] == 1.0 and h["splits"]["same direction"]["evaluable"] == 0


def test_forward_drive_keeps_the_real_camera_views(two_view, run_cli):
    root, ws, fwd, _rev = two_view
    out = root / "fwd.parquet"
    code, stdout, err = run_cli("localize", str(fwd), "--workspace", str(ws), "--map", "default@v0002", "--out", str(out))
    assert code == 0, err
    assert "against map default v0002 (12 keyframes x 2 views)" in stdout
    t = read_poses(out)
    meta = poses_metadata(t)
    assert (meta["map_keyframes"], meta["map_rows"]) == ("12", "24")  # recall@1 %'s N counts places, not views
    assert t.column("match_keyframe_index").to_pylist() == list(range(N))
    assert set(t.column("view_yaw_deg").to_pylist()) == {0.0} and set(t.column("image_view_yaw_deg").to_pylist()) == {0.0}
    np.testing.assert_allclose(t.column("heading_error_deg").to_pylist(), 0.0, atol=1e-6)
    np.testing.assert_allclose(t.column("gt_heading_to_map_deg").to_pylist(), 0.0, atol=1e-6)


def test_the_one_view_map_cannot_place_the_reversed_drive(two_view, run_cli):
    root, ws, _fwd, rev = two_view
    out = root / "rev-v1.parquet"
    code, _o, err = run_cli("localize", str(rev), "--workspace", str(ws), "--map", "default@v0003", "--out", str(out),
                            "--sequence", "0")
    assert code == 0, err
    t = read_poses(out)
    assert set(t.column("view_yaw_deg").to_pylist()) == {0.0}
    np.testing.assert_allclose(t.column("heading_error_deg").to_pylist(), 180.0, atol=1e-6)


def test_views_the_lidar_cannot_fill_give_the_smoother_no_evidence(two_view, run_cli):
    """Empty back views look alike at every keyframe: as evidence they would hold the smoother still."""
    root, ws, fwd, _rev = two_view
    empty = [np.zeros_like(place_depth(0)) for _ in range(N)]
    version = add_back_views(ws / "maps" / "default" / "v0001", load_encoder(ws / "models" / "m0" / "model.pt"), empty,
                             empty_fraction={"d0": {"0.0": 0.2, "180.0": 1.0}}, tag="empty-back")
    out = root / "fwd-empty.parquet"
    ref = f"default@{version}"
    code, _o, err = run_cli("localize", str(fwd), "--workspace", str(ws), "--map", ref, "--out", str(out))
    assert code == 0, err
    t = read_poses(out)
    assert t.column("match_keyframe_index").to_pylist() == list(range(N))
    assert set(t.column("view_yaw_deg").to_pylist()) == {0.0}
    # the same map with the guard off and the list scaled as a whole: the smoother sits on the empty views
    # (each view's own share of the evidence, the default, keeps the real views' evidence on its own)
    code, _o, err = run_cli("localize", str(fwd), "--workspace", str(ws), "--map", ref, "--out", str(out),
                            "--set", "localize.sequence_max_view_empty=1.01", "--set", "localize.sequence_view_share=0")
    assert code == 0, err
    assert read_poses(out).column("match_keyframe_index").to_pylist() != list(range(N))
