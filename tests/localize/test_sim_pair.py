"""Simulated drive -> real ingest -> build-map -> localize the same log (same-traversal): the ground truth
localize computes from the log's own poses must land on the keyframe poses ingest stored (frames and
camera-to-body conventions agree end to end). Recall needs a trained model: the demo asserts it."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stages.simulate.drive")
pytest.importorskip("stages.ingest.run")

from stages.index.loaded import open_map  # noqa: E402
from stages.index.store import resolve  # noqa: E402
from stages.localize.poses_io import read_poses  # noqa: E402
from tests.index.map_fixtures import tiny_model  # noqa: E402


def test_simulated_same_traversal_ground_truth_hits_the_keyframes(tmp_path, run_cli):
    log, ws = tmp_path / "sim0.mcap", tmp_path / "ws"
    code, out, err = run_cli("simulate", "--town", "0", "--drive", "0", "--seconds", "6", "--rate", "2",
                             "--width", "320", "--height", "100", "--no-shadows", "--out", str(log))
    assert code == 0, err
    code, out, err = run_cli("ingest", str(log), "--workspace", str(ws), "--preset", "tiny")
    assert code == 0, err
    tiny_model(ws / "models" / "m0" / "model.pt")
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--model", "m0")
    assert code == 0, err
    poses = tmp_path / "p.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(poses))
    assert code == 0, err
    t = read_poses(poses)
    lmap = open_map(resolve(ws / "maps", None)[0])
    assert lmap.manifest.drives == ["sim0"] and set(t.column("protocol").to_pylist()) == {"same-traversal"}
    assert t.num_rows == 12  # 6 s at 2 Hz, every camera frame a query
    by_stamp = {int(s): i for i, s in enumerate(lmap.stamp_ns)}
    stamps = t.column("stamp_ns").to_pylist()
    hit = [j for j, s in enumerate(stamps) if s in by_stamp]
    # every keyframe is one of the query frames (the map holds each keyframe once per view)
    assert len(hit) == lmap.manifest.keyframe_count // len(lmap.manifest.view_yaws_deg) >= 5
    gt = np.stack([np.asarray(t.column(c).to_pylist(), float) for c in ("gt_x", "gt_y", "gt_z")], 1)
    kf = lmap.positions[[by_stamp[stamps[j]] for j in hit]]
    np.testing.assert_allclose(gt[hit], kf, atol=0.01)
    assert np.nanmax(np.asarray(t.column("gt_nearest_map_m").to_pylist(), float)) <= 5.0 + 0.01


def test_localize_from_python_writes_what_the_cli_writes(tmp_path, run_cli):
    """The stage API (stages.localize.api.localize: config and paths in, a result naming what it wrote) is
    the CLI's path: the same table, row for row, and a summary per log."""
    from pipeline.config import build_config
    from stages.localize.api import LocalizePaths, localize

    log, ws = tmp_path / "sim0.mcap", tmp_path / "ws"
    assert run_cli("simulate", "--town", "0", "--drive", "0", "--seconds", "6", "--rate", "2", "--width", "320",
                   "--height", "100", "--no-shadows", "--out", str(log))[0] == 0
    assert run_cli("ingest", str(log), "--workspace", str(ws), "--preset", "tiny")[0] == 0
    tiny_model(ws / "models" / "m0" / "model.pt")
    assert run_cli("build-map", "--workspace", str(ws), "--model", "m0")[0] == 0
    cli_out = tmp_path / "cli.parquet"
    code, _, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(cli_out), "--sequence", "4")
    assert code == 0, err
    folder, _ = resolve(ws / "maps", None)
    seen = []
    cfg = build_config("paper", overrides=["localize.sequence_window=4"])
    res = localize(cfg, LocalizePaths((log,), folder, ws / "models" / "m0" / "model.pt", tmp_path / "api.parquet"),
                   on_map=lambda lmap: seen.append(lmap.manifest.keyframe_count))
    assert res.out == tmp_path / "api.parquet" and res.rows == 12 and seen == [open_map(folder).manifest.keyframe_count]
    [s] = res.logs
    assert (s.drive, s.queries, s.protocol, s.window.frames) == ("sim0", 12, "same-traversal", 4)
    assert s.median_error_m is not None and s.median_error_m >= 0
    a, b = read_poses(cli_out), read_poses(res.out)
    assert a.column_names == b.column_names and a.num_rows == b.num_rows and a.schema.metadata == b.schema.metadata
    for c in ("stamp_ns", "match_id", "x", "y", "score", "topk_ids", "image_match_id", "view_yaw_deg"):
        assert a.column(c).to_pylist() == b.column(c).to_pylist(), c
