"""Exports read back: TUM text parsed (and by evo when installed), MCAP by mcap's reader + ROS 2 decoder."""
from __future__ import annotations

import numpy as np
import pytest

from stages.export.tum import read_tum, tum_text
from stages.localize.poses_io import write_poses
from tests.evaluate.poses_fixtures import HAND_MADE, make_table


@pytest.fixture
def poses_file(tmp_path):
    path = tmp_path / "poses.parquet"
    write_poses(make_table(HAND_MADE, map_keyframes=150), path)
    return path


def test_tum_exact_stamps_and_nan_rows_skipped():
    text = tum_text(np.array([1_317_000_000_123_456_789, 5]), np.array([[1, 2, 3, 0, 0, 0, 1.0], [np.nan] * 7]))
    assert text == "1317000000.123456789 1 2 3 0 0 0 1\n"


def test_cli_tum_and_mcap_read_back(poses_file, tmp_path, run_cli):
    est, gt, mc = tmp_path / "est.txt", tmp_path / "gt.txt", tmp_path / "out.mcap"
    code, out, err = run_cli("export", str(poses_file), "--tum", str(est), "--gt-tum", str(gt), "--mcap", str(mc))
    assert code == 0, err
    t, p = read_tum(est)
    assert len(t) == 5
    np.testing.assert_allclose(t, 1e9 + 0.5 * np.arange(5))
    np.testing.assert_allclose(p[:, 0], [5.0, 130.0, 300.0, 420.0, 0.0])
    np.testing.assert_allclose(p[:, 3:], [[0, 0, 0, 1.0]] * 5)
    tg, pg = read_tum(gt)
    assert len(tg) == 4  # the query without ground truth is left out
    np.testing.assert_allclose(pg[:, 0], [0.0, 100.0, 200.0, 400.0])
    try:
        from evo.tools import file_interface
    except ImportError:
        pass  # evo is optional; the TUM format is checked above
    else:
        traj = file_interface.read_tum_trajectory_file(str(est))
        assert traj.num_poses == 5

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(mc, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        msgs = list(reader.iter_decoded_messages())
    poses = [(c.topic, s.name, m, d) for s, c, m, d in msgs if c.topic == "/modalink/pose"]
    marks = [(c.topic, s.name, m, d) for s, c, m, d in msgs if c.topic == "/modalink/matches"]
    assert len(poses) == 5 and len(marks) == 5
    assert poses[0][1] == "geometry_msgs/msg/PoseStamped" and marks[0][1] == "visualization_msgs/msg/MarkerArray"
    assert [d.pose.position.x for *_, d in poses] == [5.0, 130.0, 300.0, 420.0, 0.0]
    assert poses[1][3].header.stamp.sec == 10**9 and poses[1][3].header.stamp.nanosec == 500_000_000
    assert poses[1][2].log_time == 10**18 + 500_000_000
    m0, m1, m4 = marks[0][3].markers, marks[1][3].markers, marks[4][3].markers
    assert len(m0) == 2 and len(m4) == 1  # sphere + truth line; no line without ground truth
    assert m0[0].color.g > 0.5 and m1[0].color.r > 0.5  # q0 within 10 m (green), q1 30 m off (red)
    assert [(p.x, p.y) for p in m1[1].points] == [(100.0, 0.0), (130.0, 0.0)]


def test_mcap_reads_in_rosbags_anyreader_with_the_poses(poses_file, tmp_path, run_cli):
    """A third-party ROS 2 reader (rosbags' AnyReader opens a bare .mcap) finds the types and decodes the poses."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    mc = tmp_path / "poses.mcap"
    code, _, err = run_cli("export", str(poses_file), "--mcap", str(mc), "--frame-id", "odom")
    assert code == 0, err
    with AnyReader([mc], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == {"/modalink/pose": "geometry_msgs/msg/PoseStamped",
                         "/modalink/matches": "visualization_msgs/msg/MarkerArray"}
        pose_conns = [c for c in reader.connections if c.topic == "/modalink/pose"]
        got = [(t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages(connections=pose_conns)]
        marks = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()
                 if c.topic == "/modalink/matches"]
    assert [t for t, _ in got] == [10**18 + i * 500_000_000 for i in range(5)]
    assert [m.pose.position.x for _, m in got] == [5.0, 130.0, 300.0, 420.0, 0.0]
    assert [(m.pose.position.y, m.pose.position.z) for _, m in got] == [(0.0, 0.0)] * 5
    assert [(m.pose.orientation.x, m.pose.orientation.w) for _, m in got] == [(0.0, 1.0)] * 5
    assert {m.header.frame_id for _, m in got} == {"odom"}
    assert (got[1][1].header.stamp.sec, got[1][1].header.stamp.nanosec) == (10**9, 500_000_000)
    assert [len(m.markers) for m in marks] == [2, 2, 2, 2, 1]


def test_nothing_to_export_is_a_clear_error(poses_file, run_cli):
    code, out, err = run_cli("export", str(poses_file))
    assert code == 5 and "nothing to export: give --tum FILE, --gt-tum FILE and/or --mcap FILE" in err


def test_a_poses_file_of_several_drives_is_exported_one_drive_at_a_time(tmp_path, run_cli):
    queries = [dict(q, drive="a") for q in HAND_MADE] + [dict(q, drive="b") for q in HAND_MADE]
    path = tmp_path / "two.parquet"
    write_poses(make_table(queries, map_keyframes=150), path)
    tum = tmp_path / "x.tum"
    code, _out, err = run_cli("export", str(path), "--tum", str(tum))
    assert code == 5 and err == (f"modalink: error: {path} holds 2 drives (a, b); export one at a time with --drive "
                                 "ID\n") and not tum.exists()
    code, out, err = run_cli("export", str(path), "--tum", str(tum), "--drive", "b")
    assert code == 0, err
    stamps = read_tum(tum)[0]
    assert len(stamps) == len(HAND_MADE) and np.all(np.diff(stamps) > 0)  # one drive: time only goes forward
    assert run_cli("export", str(path), "--tum", str(tum), "--drive", "c")[2] == (
        f"modalink: error: --drive c: not in {path} (drives: a, b)\n")
    for bad in ("0", "-1", "nan", "inf"):
        code, _out, err = run_cli("export", str(path), "--mcap", str(tmp_path / "p.mcap"), "--drive", "a",
                                  "--threshold-m", bad)
        assert code == 5 and "--threshold-m must be a finite distance > 0 m" in err, bad
