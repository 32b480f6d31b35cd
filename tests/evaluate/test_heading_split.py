"""evaluate's split by heading against the map (same direction, opposite, crossing) and the heading-correct
rate, by definition on hand-made poses 1.2 rows; poses 1.1 files still evaluate, with a note."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from schemas.poses import HEADING_COLS
from stages.evaluate.heading import split_of
from stages.evaluate.run import evaluate_table
from stages.localize.heading import angle_between_deg, heading_deg
from stages.localize.poses_io import read_poses, write_poses
from tests.evaluate.poses_fixtures import make_table

# (gt x, estimate x, nearest map m, heading vs map deg, heading error deg); all on the x axis
ROWS = [
    (0.0, 5.0, 5.0, 10.0, 5.0),  # same direction, correct, heading ok
    (100.0, 130.0, 4.0, 30.0, 170.0),  # same direction, wrong place, heading wrong
    (200.0, 204.0, 2.0, 170.0, 10.0),  # opposite, correct, heading ok
    (300.0, 303.0, 3.0, 150.0, 100.0),  # opposite, correct, heading wrong
    (400.0, 450.0, 1.0, 90.0, 3.0),  # crossing, wrong place, heading ok
    (500.0, 501.0, 1.0, None, None),  # evaluable, but no heading
    (600.0, 601.0, 25.0, 0.0, 0.0),  # no mapped place within 10 m: not evaluable
]


def _table(image_error=None):
    t = make_table([{"gt": (g, 0.0, 0.0), "topk": [(e, 0.0, 0.0)], "nearest": n} for g, e, n, _r, _h in ROWS],
                   map_keyframes=150, extra_meta={"sequence_window": 20, "sequence_mode": "smooth"})
    cols = {"gt_heading_to_map_deg": [r[3] for r in ROWS], "heading_error_deg": [r[4] for r in ROWS]}
    if image_error is not None:
        cols["image_heading_error_deg"] = image_error
        for c in ("image_topk_x", "image_topk_y", "image_topk_z"):
            cols[c] = t.column(c.removeprefix("image_")).to_pylist()
        cols["image_topk_ids"] = t.column("topk_ids").to_pylist()
    for name, values in cols.items():
        i = t.schema.get_field_index(name)
        t = t.set_column(i, t.schema.field(i), pa.array(values, t.schema.field(i).type))
    return t


def test_split_bounds():
    assert split_of(np.array([0.0, 44.9, 45.0, 90.0, 135.0, 135.1, 180.0, np.nan])).tolist() == [
        "same direction", "same direction", "crossing", "crossing", "crossing", "opposite", "opposite", ""]


def test_heading_of_camera_poses_and_wrapped_errors():
    from scipy.spatial.transform import Rotation

    # optical frame: a camera looking along world +x, then yawed counter-clockwise (left) about world z
    look_x = Rotation.from_matrix([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    quats = np.stack([(Rotation.from_euler("z", yaw, degrees=True) * look_x).as_quat() for yaw in (0, 90, 180, -135)])
    np.testing.assert_allclose(heading_deg(quats), [0.0, 90.0, -180.0, -135.0], atol=1e-9)
    pitched = (Rotation.from_euler("z", 30, degrees=True) * look_x * Rotation.from_euler("x", -10, degrees=True)).as_quat()
    np.testing.assert_allclose(heading_deg(pitched[None]), [30.0], atol=1e-9)  # pitch does not change heading
    np.testing.assert_allclose(angle_between_deg([170.0, -170.0, 10.0], [-170.0, 170.0, 350.0]), [20.0, 20.0, 20.0])
    assert np.isnan(heading_deg(np.full((1, 4), np.nan))[0])


def test_recall_and_heading_correct_per_split_by_definition():
    m = evaluate_table(_table(), threshold_m=10.0)["protocols"]["revisit"]
    assert m["evaluable"] == 6 and m["recall@1"] == pytest.approx(4 / 6)
    h = m["heading"]
    assert h["heading_correct"] == pytest.approx(3 / 5)  # rows 0, 2, 4 of the five evaluable with a heading
    assert h["without_heading"] == 1 and "1 evaluable queries have no heading" in h["note"]
    same, opposite, crossing = (h["splits"][s] for s in ("same direction", "opposite", "crossing"))
    assert (same["evaluable"], same["recall@1"], same["heading_correct"]) == (2, 0.5, 0.5)
    assert (opposite["evaluable"], opposite["recall@1"], opposite["heading_correct"]) == (2, 1.0, 0.5)
    assert (crossing["evaluable"], crossing["recall@1"], crossing["heading_correct"]) == (1, 0.0, 1.0)
    assert same["queries"] == 3 and same["excluded_unmapped"] == 1  # row 6: same direction, no map within 10 m


def test_image_only_heading_uses_the_images_own_heading_error():
    m = evaluate_table(_table(image_error=[90.0, 90.0, 1.0, 1.0, 1.0, None, 0.0]), threshold_m=10.0)
    hi = m["image_only"]["revisit"]["heading"]
    assert hi["heading_correct"] == pytest.approx(3 / 5)
    assert hi["splits"]["same direction"]["heading_correct"] == 0.0
    assert hi["splits"]["opposite"]["heading_correct"] == 1.0


def test_a_poses_1_1_file_evaluates_without_the_heading_figures(tmp_path, run_cli):
    t = _table()
    t = t.drop_columns(list(HEADING_COLS))
    meta = dict(t.schema.metadata)
    meta[b"modalink.schema_version"] = b"1.1"
    path = tmp_path / "old.parquet"
    pq.write_table(t.replace_schema_metadata(meta), path)
    m = evaluate_table(read_poses(path))["protocols"]["revisit"]
    assert m["recall@1"] == pytest.approx(4 / 6)
    assert "predates heading columns (poses < 1.2); its rows are left out" in m["heading"]["note"]
    code, out, err = run_cli("evaluate", str(path), "--out", str(tmp_path / "ev-old"))
    assert code == 0, err
    assert "note: revisit: this poses file predates heading columns" in out and "opposite" not in out


def test_cli_prints_the_heading_table_and_writes_it_to_metrics(tmp_path, run_cli):
    path = tmp_path / "poses.parquet"
    write_poses(_table(), path)
    code, out, err = run_cli("evaluate", str(path), "--out", str(tmp_path / "ev"))
    assert code == 0, err
    assert "by heading against the nearest mapped keyframe" in out
    opposite = next(ln for ln in out.splitlines() if ln.startswith("revisit") and "opposite" in ln)
    assert opposite.split()[2:5] == ["2", "100.0%", "-"] and opposite.split()[5] == "50.0%"
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["protocols"]["revisit"]["heading"]["splits"]["crossing"]["heading_correct"] == 1.0


def test_heading_to_map_takes_the_nearest_real_camera():
    from scipy.spatial.transform import Rotation

    from stages.localize.heading import heading_columns

    look_x = Rotation.from_matrix([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    q0 = look_x.as_quat()
    q180 = (Rotation.from_euler("z", 180, degrees=True) * look_x).as_quat()
    # keyframe at x=0: views 0 and 180; the 180 row sits 1 m nearer the query than the real camera
    pose = np.array([[0.0, 0, 0, *q0], [1.0, 0, 0, *q180], [50.0, 0, 0, *q0], [50.0, 0, 0, *q180]])
    yaw = np.float32([0, 180, 0, 180])
    gt = np.array([[1.5, 0, 0, *q180], [49.0, 0, 0, *(Rotation.from_euler("z", 90, degrees=True) * look_x).as_quat()]])
    cols = heading_columns(pose, yaw, np.array([1, 2]), gt)
    np.testing.assert_allclose(cols["gt_heading_to_map_deg"], [180.0, 90.0], atol=1e-9)  # against the real cameras
    np.testing.assert_allclose(cols["heading_error_deg"], [0.0, 90.0], atol=1e-9)
    assert cols["view_yaw_deg"] == [180.0, 0.0] and cols["image_view_yaw_deg"] == [None, None]
    # a map without real-camera rows: any view, turned back by its yaw
    only = heading_columns(pose[[1, 3]], yaw[[1, 3]], np.array([0, 1]), gt)
    np.testing.assert_allclose(only["gt_heading_to_map_deg"], [180.0, 90.0], atol=1e-9)
