"""localize end to end through the CLI: build-map from real shards, a camera-only MCAP query drive,
poses.parquet with asserted recall and errors, both protocols, and the refusals."""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from stages.localize.poses_io import poses_metadata, read_poses
from tests.index.map_fixtures import tiny_model, write_drive
from tests.localize.query_log import write_query_mcap

# Rows of the map crop equal to the whole 320 x 64 image: the query drive's CameraInfo then yields the
# same window, so RGB and depth of one place are pixel-aligned as after a real ingest.
FOV = {"out_width": 320, "out_height": 64, "lidar_max_elevation_deg": 60.0}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("loc")
    ws = root / "ws"
    write_drive(ws / "shards", "d0", list(range(12)), world_frame="odom", fov=FOV)
    write_drive(ws / "shards", "q1", list(range(12)), world_frame="odom", fov=FOV)  # same id as the query log
    tiny_model(ws / "models" / "m0" / "model.pt", seed=0)
    tiny_model(ws / "models" / "m1" / "model.pt", seed=1)
    log = write_query_mcap(root / "q1.mcap", list(range(12)))
    return root, ws, log


def test_build_map_cli_then_localize_revisit(env, run_cli):
    root, ws, log = env
    # The fixture's shards hold no LiDAR scan (nothing to render other headings from): the real view only.
    one_view = ("--set", "map.view_yaws_deg=[0]")
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", *one_view)
    assert code == 0, err
    assert "map default v0001: 12 keyframes x 1 view (0 deg) from 1 drive(s), flat index, model m0" in out
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", *one_view)
    assert code == 0 and "map default v0001 is up to date" in out
    code, out, err = run_cli("maps", "list", "--workspace", str(ws))
    assert code == 0 and "v0001 *" in out and "FlatIP" in out
    code, out, err = run_cli("maps", "show", "default@v0001", "--workspace", str(ws))
    assert code == 0 and "1536" in out and "odom" in out

    poses = root / "poses.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(poses), "--top-k", "3",
                             "--sequence", "0")
    assert code == 0, err
    t = read_poses(poses)
    assert t.num_rows == 12
    assert t.column("match_keyframe_index").to_pylist() == list(range(12))  # recall@1 = 12/12
    assert set(t.column("protocol").to_pylist()) == {"revisit"}
    assert len(t.column("topk_ids")[0].as_py()) == 10  # at least 10 kept so recall@10 can be evaluated
    # camera 0.5 m ahead of and 1.5 m above base_link; map keyframes at x = 5 k, z = 0
    np.testing.assert_allclose(t.column("gt_x").to_pylist(), 5.0 * np.arange(12) + 0.5, atol=1e-6)
    np.testing.assert_allclose(t.column("error_m").to_pylist(), np.hypot(0.5, 1.5), atol=1e-6)
    assert np.all(np.asarray(t.column("score").to_pylist()) > 0.99)
    meta = poses_metadata(t)
    assert (meta["map_name"], meta["map_version"], meta["map_keyframes"], meta["top_k"]) == ("default", "v0001", "12", "3")
    assert pq.ParquetFile(poses).schema_arrow.metadata[b"modalink.schema_version"] == b"1.5"
    # margin: best score minus the best listed score more than 20 m away (the stored list is the whole one here)
    for margin, scores, xs, ys in zip(*(t.column(c).to_pylist() for c in ("margin", "topk_scores", "topk_x", "topk_y"))):
        far = [s for s, x, y in zip(scores, xs, ys) if np.hypot(x - xs[0], y - ys[0]) > 20.0]
        assert margin == pytest.approx(scores[0] - far[0], abs=1e-6) and margin >= 0
    assert t.column("image_margin").null_count == 12  # the estimate is the image's own match
    # one view per keyframe, the real camera's: heading along +x (0 deg) for map and query alike
    assert set(t.column("view_yaw_deg").to_pylist()) == {0.0}
    np.testing.assert_allclose(t.column("heading_deg").to_pylist(), 0.0, atol=1e-6)
    np.testing.assert_allclose(t.column("heading_error_deg").to_pylist(), 0.0, atol=1e-6)
    np.testing.assert_allclose(t.column("gt_heading_to_map_deg").to_pylist(), 0.0, atol=1e-6)

    code, out, err = run_cli("evaluate", str(poses), "--out", str(root / "ev"))
    assert code == 0, err
    assert "revisit" in out and "100.0%" in out and "12" in out
    assert t.column("image_match_id").null_count == 12  # no sequence filter: no separate image columns

    # the sequence filter keeps the right chain, and the per-image ranking beside it
    seq = root / "seq.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(seq), "--sequence", "4")
    assert code == 0, err
    assert "sequence smoothing over ~4 frames" in out  # a recorded drive: smoothed over all of it by default
    s = read_poses(seq)
    assert s.column("match_keyframe_index").to_pylist() == list(range(12))
    assert s.column("image_match_id").to_pylist() == t.column("match_id").to_pylist()
    np.testing.assert_allclose(s.column("image_error_m").to_pylist(), np.hypot(0.5, 1.5), atol=1e-6)
    # the image's own margin is the plain search's; the smoothed estimate's is in the smoother's units
    np.testing.assert_allclose(s.column("image_margin").to_pylist(), t.column("margin").to_pylist(), atol=1e-6)
    assert s.column("margin").null_count == 0 and min(s.column("margin").to_pylist()) > 0
    assert (poses_metadata(s)["sequence_window"], poses_metadata(s)["sequence_mode"]) == ("4", "smooth")
    code, out, err = run_cli("evaluate", str(seq), "--out", str(root / "ev-seq"))
    assert code == 0, err
    assert "revisit (sequence smoothed, ~4 frames)" in out and "revisit (each image alone)" in out
    assert "keeping only confident estimates" in out  # every estimate right: AP and recall at any precision 100 %
    assert out.split("keeping only confident estimates")[1].splitlines()[3].split()[-4:] == ["100.0%"] * 4
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(seq), "--sequence", "4",
                             "--sequence-mode", "causal")
    assert code == 0 and "sequence filter over ~4 frames" in out, err
    assert poses_metadata(read_poses(seq))["sequence_mode"] == "causal"
    assert read_poses(seq).column("match_keyframe_index").to_pylist() == list(range(12))
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(seq), "--sequence", "4",
                             "--set", "localize.sequence_mode=online")
    assert code == 5 and err.strip().splitlines() == [
        "modalink: error: --set: localize.sequence_mode: got 'online', expected one of 'smooth', 'causal'"]
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(seq), "--sequence", "-2")
    assert code != 0 and "--sequence must be >= 0 frames or 'auto' (-1), got -2" in err
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(seq), "--sequence", "many")
    assert code != 0 and "--sequence 'many': expected a number of frames or 'auto'" in err
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(seq),
                             "--set", "localize.sequence_window=-5")
    assert code == 5 and err.strip().splitlines() == [
        "modalink: error: localize.sequence_window -5: give -1 (derived per drive), 0 (each image alone) or >= 2 frames"]
    # one frame: the filter's decay 1 - 1/window is 0 (a division by zero before this was refused)
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(seq), "--sequence", "1")
    assert code == 5 and err == ("modalink: error: --sequence 1: a one-frame window smooths nothing; give 0 (each "
                                 "image alone) or >= 2 frames\n")
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(seq),
                             "--set", "localize.sequence_window=1")
    assert code == 5 and "localize.sequence_window 1: give -1 (derived per drive), 0 (each image alone) or >= 2" in err


def test_localize_smooths_by_default_with_a_window_from_the_frame_rate(env, run_cli):
    """The card's command, no flags: smoothed, the window derived from 2 Hz queries on 5 m keyframes."""
    root, ws, log = env
    run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0")
    p = root / "default.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "default", "--out", str(p))
    assert code == 0, err
    assert "sequence smoothing over a window derived from each log's frame rate" in out
    # 20 keyframe spacings (100 m) at 10 m/s = 10 s = 20 frames at 2 Hz
    assert "sequence window 20 frames (derived: 2 Hz queries, 5 m keyframes)" in out
    t = read_poses(p)
    meta = poses_metadata(t)
    assert (meta["sequence_window"], meta["sequence_mode"], meta["sequence_windows"]) == ("20", "smooth", '{"q1": 20}')
    assert t.column("match_keyframe_index").to_pylist() == list(range(12))
    assert t.column("image_match_id").null_count == 0  # the per-image matches beside the smoother's
    np.testing.assert_allclose(t.column("image_heading_error_deg").to_pylist(), 0.0, atol=1e-6)
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "default", "--out", str(p),
                             "--sequence", "auto", "--every", "2")
    assert code == 0 and "sequence window 10 frames (derived: 1 Hz queries, 5 m keyframes)" in out, err
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "default", "--out", str(p),
                             "--set", "localize.sequence_window=0")
    assert code == 0 and "sequence" not in out.split("\n")[0], err
    assert read_poses(p).column("image_match_id").null_count == 12


def test_localize_centres_long_drives_only(env, run_cli):
    """A drive is searched centred by its own mean only when its queries span localize.drive_centring_min_s."""
    root, ws, log = env
    run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", "--name", "one",
            "--set", "map.view_yaws_deg=[0]")
    p = root / "centring.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "one", "--out", str(p), "--sequence", "0")
    assert code == 0, err
    assert "searched uncentred (queries span 6 s < localize.drive_centring_min_s)" in out  # 12 frames at 2 Hz
    raw = read_poses(p)
    assert poses_metadata(raw)["centred_drives"] == '{"q1": false}'
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "one", "--out", str(p), "--sequence", "0",
                             "--set", "localize.drive_centring_min_s=5")
    assert code == 0 and "searched centred by the drive's mean" in out, err
    t = read_poses(p)
    assert poses_metadata(t)["centred_drives"] == '{"q1": true}'
    assert t.column("match_keyframe_index").to_pylist() == list(range(12))
    # the centred scores are cosines of centred descriptors: lower than the raw ones (> 0.99), still the best
    raw_s, cen_s = np.asarray(raw.column("score").to_pylist()), np.asarray(t.column("score").to_pylist())
    assert np.all(cen_s < raw_s) and np.all(cen_s > 0.5)
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "one", "--out", str(p), "--sequence", "0",
                             "--set", "localize.drive_centring=false", "--set", "localize.drive_centring_min_s=5")
    assert code == 0 and "centred" not in out, err
    np.testing.assert_allclose(read_poses(p).column("score").to_pylist(), raw_s, atol=1e-6)


def test_localize_every_keyframes_and_same_traversal(env, run_cli):
    root, ws, log = env
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--drives", "q1", "--model", "m0", "--name", "self")
    assert code == 0, err
    p = root / "self.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "self@v0001", "--out", str(p), "--every", "3")
    assert code == 0, err
    t = read_poses(p)
    assert t.column("frame_index").to_pylist() == [0, 3, 6, 9]
    assert t.column("match_keyframe_index").to_pylist() == [0, 3, 6, 9]
    assert set(t.column("protocol").to_pylist()) == {"same-traversal"}
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "self", "--out", str(p), "--keyframes", "10m")
    assert code == 0, err
    assert read_poses(p).column("frame_index").to_pylist() == [0, 2, 4, 6, 8, 10]


def test_refusals(env, run_cli):
    root, ws, log = env
    out_p = root / "x.parquet"
    run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", "--set", "map.view_yaws_deg=[0]")
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "default", "--model", "m1", "--out", str(out_p))
    assert code == 5
    assert "map default v0001 was built with model 'm0' (sha256" in err and "pass that model with --model or rebuild the map" in err
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "default", "--preset", "paper", "--out", str(out_p))
    assert code == 5 and "was built with the 'tiny' preset, not 'paper'" in err
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--out", str(out_p), "--every", "2", "--keyframes", "5m")
    assert code == 5 and "--every and --keyframes exclude each other" in err
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "nope", "--out", str(out_p))
    assert code == 6 and "no map named 'nope'" in err
    code, out, err = run_cli("build-map", "--workspace", str(root / "empty"))
    assert code == 6 and "no ingested drives" in err
    assert not out_p.exists()


def test_logs_of_one_drive_id_are_refused_and_reader_warnings_are_said(env, run_cli, tmp_path):
    import shutil

    root, ws, log = env
    one_view = ("--set", "map.view_yaws_deg=[0]")
    assert run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", *one_view)[0] == 0
    days = [tmp_path / f"day{i}" / "q1.mcap" for i in (1, 2)]  # per-day folders of the same file name
    for d in days:
        d.parent.mkdir()
        shutil.copyfile(log, d)
    out_file = tmp_path / "p.parquet"
    code, out, err = run_cli("localize", *map(str, days), "--workspace", str(ws), "--out", str(out_file))
    assert code == 5 and err == (f"modalink: error: several logs map to drive id q1 ({days[0]}, {days[1]}); their rows "
                                 "would be one drive: localize them in separate calls (--out each its own file)\n")
    assert not out_file.exists()
    (tmp_path / "dup").mkdir()
    dup = write_query_mcap(tmp_path / "dup" / "q1.mcap", list(range(12)), duplicated=(3, 7))
    code, out, err = run_cli("localize", str(dup), "--workspace", str(ws), "--out", str(out_file))
    assert code == 0, err
    assert "/camera/image_raw: 2 message(s) with a duplicate stamp dropped" in err
    assert "q1.mcap: skipped while reading: camera_duplicate_stamp 2" in err
    assert read_poses(out_file).num_rows == 12
