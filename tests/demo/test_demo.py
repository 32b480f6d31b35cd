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
    # the stages before training took far less than the 9.5-minute budget: training keeps --train-minutes
    assert json.loads((out / "demo_budget.json").read_text())["chosen_train_minutes"] == 1
    assert "train.max_minutes=1" in stdout and "== training budget" not in stdout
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


class _Lines:
    """Collects what the demo would print."""

    def __init__(self):
        self.lines: list[str] = []

    def info(self, text: str) -> None:
        self.lines.append(text)


def test_training_gets_what_the_stages_before_it_leave_of_the_budget():
    from pipeline.commands.demo import training_minutes

    # a fast machine (170 s before training): the cap
    assert training_minutes(4.5, 9.5, 170.0) == 4.5
    # a slow one (376 s before training): 570 - 376 - (10 + 0.15 * 376) = 127.6 s
    assert training_minutes(4.5, 9.5, 376.0) == pytest.approx(127.6 / 60, abs=0.005)
    # nothing left: still the floor, never more than the cap
    assert training_minutes(4.5, 9.5, 560.0) == 0.5
    assert training_minutes(0.2, 9.5, 560.0) == 0.2
    # no whole-demo budget: the cap whatever came before
    assert training_minutes(4.5, 0, 5000.0) == 4.5


def test_training_budget_is_chosen_once_and_kept_for_a_rerun(tmp_path):
    import json

    from pipeline.commands.demo import BUDGET_FILE, _training_minutes

    ui = _Lines()
    first = _training_minutes(ui, tmp_path, 4.5, 9.5, 376.0)
    assert first == pytest.approx(2.13, abs=0.005)
    assert any("training budget 2.13 min (not 4.5)" in ln and "376 s" in ln for ln in ui.lines)
    kept = json.loads((tmp_path / BUDGET_FILE).read_text())
    assert kept["chosen_train_minutes"] == first and kept["elapsed_before_s"] == 376.0
    # a rerun skips the finished stages (little time before training) but resumes the same training
    assert _training_minutes(_Lines(), tmp_path, 4.5, 9.5, 3.0) == first
    # other options: chosen again
    assert _training_minutes(_Lines(), tmp_path, 3.0, 9.5, 3.0) == 3.0
    # an unreadable file is chosen again, not an error
    (tmp_path / BUDGET_FILE).write_text("{not json")
    assert _training_minutes(_Lines(), tmp_path, 4.5, 9.5, 100.0) == 4.5


@pytest.mark.parametrize("content", [b"[1, 2]", b'"x"', bytes(range(128, 160)),
                                     b'{"train_minutes": 4.5, "budget_minutes": 9.5, "chosen_train_minutes": NaN}',
                                     b'{"train_minutes": 4.5, "budget_minutes": 9.5, "chosen_train_minutes": -1}',
                                     b'{"train_minutes": 4.5, "budget_minutes": 9.5, "chosen_train_minutes": 1e9}'],
                         ids=["a-list", "a-string", "not-text", "nan", "negative", "above-the-cap"])
def test_a_budget_file_the_demo_could_not_have_written_is_chosen_again(tmp_path, content):
    """A garbage demo_budget.json (not a table, not text, a budget outside 0 < minutes <= cap) is not an
    internal error nor a training of NaN or 1e9 minutes: the budget is chosen again and the file rewritten."""
    import json

    from pipeline.commands.demo import BUDGET_FILE, _training_minutes

    (tmp_path / BUDGET_FILE).write_bytes(content)
    assert _training_minutes(_Lines(), tmp_path, 4.5, 9.5, 100.0) == 4.5
    assert json.loads((tmp_path / BUDGET_FILE).read_text())["chosen_train_minutes"] == 4.5
