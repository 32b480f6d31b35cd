"""`modalink demo` at a reduced size: every stage runs through the real CLI and leaves its artefacts, and
the recall it prints is the one recomputed here from poses.parquet.

A 24 s drive 1 starts elsewhere on the loop than drive 0 and would not overlap a 24 s drive 0, so the
reduced demo localizes drive 0's own camera images (the paper's same-traversal protocol); the full-size
revisit demo is run by hand (see the closing notes)."""
from __future__ import annotations

import json
import re

import numpy as np
import pyarrow.parquet as pq
import pytest


ARGS = ("demo", "--seconds", "24", "--rate", "2", "--map-rate", "2", "--train-drives", "3", "--train-seconds", "12",
        "--epochs", "1", "--train-minutes", "1", "--query-drive", "0")


@pytest.mark.slow
def test_demo_reduced_size_end_to_end(run_cli, tmp_path):
    out = tmp_path / "demo"
    code, stdout, err = run_cli(*ARGS, "--out", out)
    assert code == 0, err
    for stage in ("simulate drive 0", "simulate drive 2", "simulate drive 3", "== ingest", "ingest training pairs",
                  "train the tiny preset", "build the map", "localize town0_drive0", "evaluate town0_drive0",
                  "localize town0_drive2", "evaluate town0_drive2", "demo finished in"):
        assert stage in stdout
    # no --sequence flag reaches localize: its default (smoothed, window from the 2 Hz frame rate) is used
    assert "--sequence" not in stdout
    found = re.findall(r"sequence window (\d+) frames \(derived: 2 Hz queries, ([\d.]+) m keyframes\)", stdout)
    assert len(found) == 2  # drives 0 and 2
    window = int(found[0][0])
    # 20 keyframe spacings at 10 m/s in 0.5 s frames (the spacing is printed to 3 digits)
    assert abs(window - 20 * float(found[0][1]) / 5.0) <= 0.6
    ws = out / "workspace"
    manifests = {d: json.loads((ws / "shards" / d / "manifest.json").read_text())
                 for d in ("town0_drive0", "town0_drive0_1m", "town0_drive3")}
    # 24 s at ~10 m/s is ~200+ m: dozens of 5 m keyframes; at 2 Hz the 1 m spacing keeps every frame
    assert 20 <= manifests["town0_drive0"]["counts"]["keyframes"] <= 60
    assert manifests["town0_drive0_1m"]["counts"]["keyframes"] == 48
    assert manifests["town0_drive3"]["counts"]["keyframes"] == 24
    model = json.loads((ws / "models" / "demo" / "manifest.json").read_text())
    assert sorted(s["drive_id"] for s in model["shard_sets"]) == ["town0_drive0_1m", "town0_drive3"]
    assert (ws / "models" / "demo" / "model.pt").is_file()
    assert (ws / "maps" / "demo" / "CURRENT").read_text().strip() == "v0001"
    poses = pq.read_table(out / "poses.parquet").to_pydict()
    n = len(poses["stamp_ns"])
    assert n >= 40  # every camera frame of the drive (2 Hz x 24 s)
    assert set(poses["protocol"]) == {"same-traversal"}
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    revisit = metrics["protocols"]["same-traversal"]
    assert metrics["sequence_window"] == window and "same-traversal" in metrics["image_only"]
    assert metrics["sequence_mode"] == "smooth"  # a recorded drive: smoothed over all of it
    # Recompute recall@1 within 10 m by its definition: the top-1 match lies within 10 m of the truth,
    # over the queries that have a map keyframe within 10 m.
    gt = np.stack([np.array(poses[c], float) for c in ("gt_x", "gt_y", "gt_z")], axis=1)
    top1 = np.stack([np.array([r[0] for r in poses[c]], float) for c in ("topk_x", "topk_y", "topk_z")], axis=1)
    near = np.array(poses["gt_nearest_map_m"], float)
    counted = near <= 10.0
    r1 = float(np.mean(np.linalg.norm(top1 - gt, axis=1)[counted] <= 10.0))
    assert revisit["evaluable"] == int(counted.sum()) and revisit["evaluable"] >= 0.5 * n
    assert revisit["recall@1"] == pytest.approx(r1, abs=1e-12)
    assert f"{100 * r1:.1f}" in stdout  # the table the demo printed carries the same number
    # drive 2 (drive 0's loop the other way) against the same map, in the side-by-side table
    side = stdout[stdout.index("== recall@1 within 10 m, each query drive against the map of drive 0"):]
    row0 = next(ln for ln in side.splitlines() if ln.startswith("town0_drive0"))
    assert row0.split()[1:3] == [str(revisit["evaluable"]), f"{100 * r1:.1f}%"]
    assert any(ln.startswith("town0_drive2") for ln in side.splitlines())
    m2 = json.loads((out / "eval_drive2" / "metrics.json").read_text())
    p2 = pq.read_table(out / "poses_drive2.parquet")
    assert m2["protocols"]["revisit"]["queries"] == p2.num_rows >= 40
    assert set(m2["protocols"]["revisit"]["heading"]["splits"]) == {"same direction", "opposite", "crossing"}
    assert (out / "eval" / "recall_at_n.png").is_file() and (out / "eval" / "trajectory.png").is_file()
    # A rerun resumes: every finished stage is a no-op.
    code, stdout, err = run_cli(*ARGS, "--out", out)
    assert code == 0, err
    assert "up to date" in stdout



def test_reversed_drive_must_be_another_drive(run_cli, tmp_path):
    code, _out, err = run_cli("demo", "--out", tmp_path / "d", "--reversed-drive", "1")
    assert code != 0 and "--reversed-drive 1 must differ from the map drive 0 and --query-drive 1" in err
    code, _out, err = run_cli("demo", "--out", tmp_path / "d", "--train-drives", "2,3")
    assert code != 0 and "must not hold the map drive 0 or a query drive (1, 2)" in err
    assert not (tmp_path / "d" / "logs").exists() or not any((tmp_path / "d" / "logs").iterdir())
