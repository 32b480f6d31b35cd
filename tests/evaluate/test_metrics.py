"""recall@N and recall@1 % on hand-made poses, by definition (exact fractions), per protocol, and the CLI."""
from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
import pytest

from schemas.errors import ConfigError, InputError
from stages.evaluate.metrics import one_percent_n
from stages.evaluate.run import evaluate_table
from stages.localize.poses_io import read_poses, write_poses
from tests.evaluate.poses_fixtures import HAND_MADE, make_table


def test_one_percent_rounds_half_up():
    assert [one_percent_n(m) for m in (10, 149, 150, 250, 1000, 100_000)] == [1, 1, 2, 3, 10, 1000]


def test_recall_by_definition():
    m = evaluate_table(make_table(HAND_MADE, map_keyframes=150), threshold_m=10.0)
    r = m["protocols"]["revisit"]
    assert (r["queries"], r["evaluable"], r["excluded_unmapped"], r["excluded_no_gt"]) == (5, 3, 1, 1)
    assert r["one_percent_n"] == 2
    assert r["recall@1"] == pytest.approx(1 / 3)
    assert r["recall@5"] == pytest.approx(2 / 3)
    assert r["recall@10"] == pytest.approx(3 / 3)
    assert r["recall@1%"] == pytest.approx(2 / 3)
    np.testing.assert_allclose(r["recall_curve"], [1 / 3] + [2 / 3] * 4 + [1.0] * 5)
    by_t = {s["threshold_m"]: s for s in r["sweep"]}
    assert sorted(by_t) == [5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0]
    # 5 m: all three mapped queries evaluable (nearest <= 5), q1's 104 m match at 4 m counts at N=2
    assert (by_t[5.0]["evaluable"], by_t[5.0]["recall@1"], by_t[5.0]["recall@5"]) == (3, pytest.approx(1 / 3), pytest.approx(2 / 3))
    # 30 m: q3 becomes evaluable and its 20 m match counts; q1's match at exactly 30 m counts (<=)
    assert (by_t[30.0]["evaluable"], by_t[30.0]["recall@1"]) == (4, pytest.approx(3 / 4))
    assert by_t[50.0]["recall@1"] == pytest.approx(3 / 4)


def test_protocols_are_separate_and_short_lists_give_none():
    rows = [dict(q, protocol="same-traversal", drive="m0") for q in HAND_MADE[:2]] + HAND_MADE[2:3]
    m = evaluate_table(make_table(rows, map_keyframes=2000, k=10), threshold_m=10.0)
    same, rev = m["protocols"]["same-traversal"], m["protocols"]["revisit"]
    assert (same["evaluable"], same["recall@1"], same["recall@5"]) == (2, 0.5, 1.0)
    assert (rev["evaluable"], rev["recall@1"], rev["recall@10"]) == (1, 0.0, 1.0)
    assert same["one_percent_n"] == 20 and same["recall@1%"] is None  # only 10 matches stored
    assert same["drives"] == ["m0"] and rev["drives"] == ["q"]


def test_sequence_mode_is_reported_and_older_files_read_as_causal():
    plain = evaluate_table(make_table(HAND_MADE, map_keyframes=150))
    assert (plain["sequence_window"], plain["sequence_mode"]) == (0, "")
    smooth = evaluate_table(make_table(HAND_MADE, map_keyframes=150, extra_meta={"sequence_window": 20, "sequence_mode": "smooth"}))
    assert (smooth["sequence_window"], smooth["sequence_mode"]) == (20, "smooth")
    # poses 1.1 written before smoothing existed: a window, no mode -> the causal filter wrote it
    old = evaluate_table(make_table(HAND_MADE, map_keyframes=150, extra_meta={"sequence_window": 20}))
    assert old["sequence_mode"] == "causal"


def test_no_ground_truth_is_a_clear_error(tmp_path):
    t = make_table([HAND_MADE[4]], map_keyframes=10)
    with pytest.raises(InputError, match="no query has ground truth in the map's world frame; nothing to evaluate"):
        evaluate_table(t, where="p.parquet")


def test_cli_table_json_and_plots(tmp_path, run_cli):
    path = tmp_path / "poses.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=150), path)
    assert read_poses(path).num_rows == 5
    code, out, err = run_cli("evaluate", str(path), "--out", str(tmp_path / "ev"))
    assert code == 0, err
    assert "revisit" in out and "33.3%" in out and "66.7%" in out and "100.0%" in out and "(N=2)" in out
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["protocols"]["revisit"]["recall@1"] == pytest.approx(1 / 3)
    for name in ("recall_at_n.png", "trajectory.png"):
        img = mpimg.imread(tmp_path / "ev" / name)
        assert img.ndim == 3 and img.shape[0] >= 300 and img.shape[1] >= 400
    code, out, err = run_cli("evaluate", str(tmp_path / "missing.parquet"))
    assert code == 2 and "missing.parquet: not found; write it with `modalink localize LOG --out missing.parquet`" in err
    bad = tmp_path / "bad.parquet"
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"a": [1]}), bad)
    code, out, err = run_cli("evaluate", str(bad))
    assert code == 2 and "not a modalink.poses file" in err


def test_evaluate_from_python_names_what_it_wrote(tmp_path):
    from stages.evaluate.api import EvaluatePaths, evaluate

    path = tmp_path / "poses.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=150), path)
    res = evaluate(EvaluatePaths(path, tmp_path / "ev"), threshold_m=10.0)
    assert res.metrics_json == tmp_path / "ev" / "metrics.json" and json.loads(res.metrics_json.read_text()) == res.metrics
    assert res.metrics["protocols"]["revisit"]["recall@1"] == pytest.approx(1 / 3)
    assert res.recall_plot.is_file() and res.trajectory_plot.is_file()
    for bad in (0, -1.0, float("inf"), float("nan")):  # inf counted every query in and wrote Infinity into JSON
        with pytest.raises(ConfigError, match=r"--threshold-m must be a finite distance > 0 m, got "):
            evaluate(EvaluatePaths(path, tmp_path / "ev2"), threshold_m=bad)
    assert not (tmp_path / "ev2").exists()


def test_recall_plot_without_curves_says_so_and_warns_nothing(tmp_path):
    import warnings

    from stages.evaluate.plots import plot_recall_curve

    metrics = {"threshold_m": 10.0, "map_name": "m", "map_version": "v0001",
               "protocols": {"revisit": {"recall_curve": []}}}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # matplotlib's "No artists with labels" was a UserWarning
        plot_recall_curve(metrics, tmp_path / "r.png")
    img = mpimg.imread(tmp_path / "r.png")
    assert img.shape[:2] == (350, 500)
