"""Precision-recall over the margin: hand-computed AP and recall at a precision, off-map queries counted."""
from __future__ import annotations

import numpy as np
import pytest

from stages.evaluate.precision import precision_recall
from stages.evaluate.run import evaluate_table
from tests.evaluate.poses_fixtures import HAND_MADE, make_table


def test_average_precision_and_recall_at_precision_by_hand():
    # ranks 1..5: right, wrong, right, wrong, right; 4 queries could be right (one never is)
    r = precision_recall(np.array([0.9, 0.8, 0.7, 0.6, 0.5]), np.array([1, 0, 1, 0, 1], bool), 4)
    assert r["ap"] == pytest.approx((1 + 2 / 3 + 3 / 5) / 4)
    assert r["recall_at_p90"] == r["recall_at_p95"] == r["recall_at_p99"] == pytest.approx(0.25)
    assert r["accepted_max"] == 5


def test_ties_are_accepted_together_and_nan_never():
    # two queries tie at the top: kept together they are 1 of 2 right, never 100 % precise
    r = precision_recall(np.array([0.9, 0.9, 0.5]), np.array([1, 0, 1], bool), 2)
    assert r["ap"] == pytest.approx((0.5 + 2 / 3) / 2)
    assert r["recall_at_p90"] == 0.0
    # the same queries in the other order give the same figures (ties do not depend on row order)
    assert precision_recall(np.array([0.9, 0.9, 0.5]), np.array([0, 1, 1], bool), 2) == r
    r = precision_recall(np.array([np.nan, 0.5]), np.array([1, 1], bool), 2)
    assert (r["ap"], r["recall_at_p99"], r["accepted_max"]) == (0.5, 0.5, 1)
    assert precision_recall(np.array([np.nan, np.nan]), np.array([1, 1], bool), 2) is None
    assert precision_recall(np.array([0.1]), np.array([False]), 0) is None


def test_a_perfect_ranking_beats_a_reversed_one():
    rng = np.random.default_rng(0)
    correct = rng.random(200) < 0.4
    conf = correct + rng.random(200) * 0.5  # every right estimate above every wrong one
    good = precision_recall(conf, correct, int(correct.sum()))
    bad = precision_recall(-conf, correct, int(correct.sum()))
    assert good["ap"] == pytest.approx(1.0) and good["recall_at_p99"] == pytest.approx(1.0)
    assert bad["ap"] < 0.5 and bad["recall_at_p90"] == 0.0


def test_evaluate_counts_off_map_queries_as_wrong_and_skips_old_files():
    # HAND_MADE at 10 m: only query 0 is right at 1; query 3 has no map place within 10 m; query 4 no gt
    confident_off_map = [dict(q, margin=m) for q, m in zip(HAND_MADE, [0.1, 0.5, 0.3, 0.9, 0.7])]
    pr = evaluate_table(make_table(confident_off_map, map_keyframes=100))["protocols"]["revisit"]["precision"]
    assert pr["ap"] == pytest.approx(0.25 / 3)  # the right one ranked 4th of 4 judged: precision 1/4, 3 evaluable
    assert pr["accepted_max"] == 4  # the query without ground truth is not judged
    right_first = [dict(q, margin=m) for q, m in zip(HAND_MADE, [0.9, 0.1, 0.2, 0.3, 0.0])]
    pr = evaluate_table(make_table(right_first, map_keyframes=100))["protocols"]["revisit"]["precision"]
    assert pr["ap"] == pytest.approx(1 / 3) and pr["recall_at_p99"] == pytest.approx(1 / 3)
    assert "precision" not in evaluate_table(make_table(HAND_MADE, map_keyframes=100))["protocols"]["revisit"]


def test_an_edited_estimate_or_a_retyped_column_is_refused(tmp_path):
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from schemas.errors import InputError
    from stages.evaluate.api import EvaluatePaths, evaluate
    from stages.localize.poses_io import write_poses

    table = make_table(HAND_MADE, map_keyframes=100)
    shifted = table.set_column(table.column_names.index("x"), "x", pc.add(table["x"], 1000.0))
    write_poses(shifted, tmp_path / "shifted.parquet")
    with pytest.raises(InputError, match=r"shifted.parquet: row 0 \(and 4 more\): the estimate x, y, z is not the first "
                                         r"ranked match's position; the file was edited"):
        evaluate(EvaluatePaths(tmp_path / "shifted.parquet", tmp_path / "ev"))
    i = table.column_names.index("error_m")
    retyped = table.set_column(i, pa.field("error_m", pa.string()), pa.array(["a"] * table.num_rows))
    unsealed = {**table.schema.metadata, b"modalink.schema_version": b"1.4"}  # before the footer seal
    pq.write_table(retyped.replace_schema_metadata(unsealed), tmp_path / "retyped.parquet")
    with pytest.raises(InputError, match=r"retyped.parquet: column error_m is string, the poses contract has double"):
        evaluate(EvaluatePaths(tmp_path / "retyped.parquet", tmp_path / "ev"))
    pq.write_table(retyped.replace_schema_metadata(table.schema.metadata), tmp_path / "retyped.parquet")
    with pytest.raises(InputError, match=r"retyped.parquet: its metadata or column names do not match"):
        evaluate(EvaluatePaths(tmp_path / "retyped.parquet", tmp_path / "ev"))
