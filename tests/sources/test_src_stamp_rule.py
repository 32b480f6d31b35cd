"""Stamps that go backwards (beyond exact duplicates) stop ingest with one line naming the stream, where and
how many, for every pose source and for camera/LiDAR; ``source.backwards_stamps=drop`` drops them, counted."""
from __future__ import annotations

import numpy as np
import pytest

from fixtures_logs import (T0_NS, body_pose, drive_messages, index_log, navsatfix_msg, pose_stamped_msg, store_for,
                           tf_msg, transform_stamped, write_messages_mcap)
from pipeline.config import build_config
from schemas.errors import InputError
from stages.ingest.run import ingest_log
from stages.shards.reader import iter_records, list_parts

STORE = store_for(False)
SHIFT_NS = 2_000_500_000  # 2.0005 s


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _set_stamp(msg, ns: int) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(ns), 10**9)


def _shift_back(msgs, topic: str, first: int, count: int) -> int:
    """Shift ``count`` messages of ``topic`` back by 2.0005 s; returns how many then go backwards."""
    sel = [m for t, _mt, _s, m in msgs if t == topic]
    for m in sel[first:first + count]:
        _set_stamp(m, _stamp(m) - SHIFT_NS)
    st = np.array([_stamp(m) for m in sel])
    return int((st[1:] < np.maximum.accumulate(st)[:-1]).sum())


def test_odometry_shifted_back_is_an_error_naming_topic_time_and_count(tmp_path):
    msgs = drive_messages(n_frames=60)  # /odom at 20 Hz: 122 samples
    n_back = _shift_back(msgs, "/odom", 10, 100)
    assert n_back == 40  # samples within 2.0005 s after the shift point go below an earlier stamp
    log = write_messages_mcap(tmp_path / "odom.mcap", msgs)
    with pytest.raises(InputError, match=rf"^/odom: {n_back} pose stamp\(s\) go backwards, the first at message 10, "
                                         r"0.450 s into the stream: stamp \d+ ns is 1.9505 s before \d+ ns; fix the "
                                         r"log's clock, or drop them with --set source.backwards_stamps=drop$"):
        index_log(log)
    idx = index_log(log, backwards_stamps="drop")
    assert idx.skipped == {"pose_backwards_stamp": n_back}
    assert np.all(np.diff(idx.poses.stamps_ns) > 0) and idx.poses.stamps_ns.size == 122 - n_back


def test_drop_option_is_counted_in_the_shard_manifest(tmp_path):
    msgs = drive_messages(n_frames=31)
    n_back = _shift_back(msgs, "/odom", 20, 10)
    log = write_messages_mcap(tmp_path / "d.mcap", msgs)
    small = ["fov.out_width=16", "fov.out_height=8", "fov.lidar_max_elevation_deg=60"]
    with pytest.raises(InputError, match=r"^/odom: 10 pose stamp\(s\) go backwards"):
        ingest_log(log, tmp_path / "shards" / "d", build_config("tiny", None, small), "d")
    assert not (tmp_path / "shards" / "d").exists()
    res = ingest_log(log, tmp_path / "shards" / "d", build_config("tiny", None, small + ["source.backwards_stamps=drop"]), "d")
    assert n_back == 10 and res.manifest["skipped"]["pose_backwards_stamp"] == 10
    assert any("/odom: 10 pose(s) stamped earlier than one before them dropped" in w for w in res.warnings)
    # The kept samples are the true trajectory: keyframes on the 1 m-per-frame drive stay exact.
    recs = list(iter_records(list_parts(res.shard_dir)))
    assert [round(r.travelled_m, 6) for r in recs] == [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0]


def test_pose_stamped_and_lidar_follow_the_same_rule(tmp_path):
    msgs = drive_messages(n_frames=8, with_odom=False)
    for j in range(16):
        s = T0_NS + j * 50_000_000
        msgs.append(("/pose", "geometry_msgs/msg/PoseStamped", s, pose_stamped_msg(STORE, False, s, body_pose(j * 0.05, 2.0))))
    msgs.sort(key=lambda m: m[2])
    _shift_back(msgs, "/pose", 5, 2)
    with pytest.raises(InputError, match=r"^/pose: 2 pose stamp\(s\) go backwards, the first at message 5"):
        index_log(write_messages_mcap(tmp_path / "ps.mcap", msgs))
    msgs = drive_messages(n_frames=8)
    _shift_back(msgs, "/lidar/points", 4, 1)
    with pytest.raises(InputError, match=r"^/lidar/points: 1 message stamp\(s\) go backwards, the first at message 4"):
        index_log(write_messages_mcap(tmp_path / "lidar.mcap", msgs))


def test_tf_pose_source_follows_the_same_rule(tmp_path):
    msgs = drive_messages(n_frames=5, with_odom=False)
    for j in range(11):
        s = T0_NS + j * 50_000_000 - (SHIFT_NS if j in (6, 7) else 0)
        msgs.append(("/tf", "tf2_msgs/msg/TFMessage", T0_NS + j * 50_000_000, tf_msg(STORE, [
            transform_stamped(STORE, False, s, "odom", "base_link", body_pose(j * 0.05, 4.0))])))
    msgs.sort(key=lambda m: m[2])
    log = write_messages_mcap(tmp_path / "tf.mcap", msgs)
    with pytest.raises(InputError, match=r"^/tf odom->base_link: 2 transform stamp\(s\) go backwards, the first at "
                                         r"message 6, 0.250 s into the stream"):
        index_log(log)
    idx = index_log(log, backwards_stamps="drop")
    assert idx.poses.stamps_ns.size == 9 and idx.skipped == {"pose_backwards_stamp": 2}


def test_navsatfix_follows_the_same_rule(tmp_path):
    msgs = drive_messages(n_frames=4, with_odom=False)
    msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", T0_NS, tf_msg(STORE, [
        transform_stamped(STORE, False, T0_NS, "base_link", "gps", np.eye(4))])))
    for j in range(8):
        s = T0_NS + j * 100_000_000
        fix = navsatfix_msg(STORE, False, s - (SHIFT_NS if j == 4 else 0), 49.0 + 1e-5 * j, 8.4, 110.0)
        msgs.append(("/fix", "sensor_msgs/msg/NavSatFix", s, fix))
    msgs.sort(key=lambda m: m[2])
    with pytest.raises(InputError, match=r"^/fix: 1 pose stamp\(s\) go backwards, the first at message 4, 0.300 s"):
        index_log(write_messages_mcap(tmp_path / "gps.mcap", msgs))


@pytest.mark.parametrize("index", [True, False])
def test_mcap_written_out_of_log_time_order_reads_as_in_order(tmp_path, index):
    """MCAP's order is log time; a writer may put messages anywhere in the file (the spec allows it)."""
    from fixtures_logs import expected_image
    from stages.sources.open import open_log

    msgs = drive_messages(n_frames=12)
    ref = index_log(write_messages_mcap(tmp_path / "in_order.mcap", msgs))
    shuffled = list(msgs)
    for topic in ("/odom", "/camera/image_raw", "/lidar/points"):
        at = [i for i, m in enumerate(shuffled) if m[0] == topic]
        for a, b in ((at[3], at[4]), (at[7], at[9])):  # file order only: each keeps its log time and stamp
            shuffled[a], shuffled[b] = shuffled[b], shuffled[a]
    path = write_messages_mcap(tmp_path / "shuffled.mcap", shuffled, index=index)
    idx = index_log(path)
    np.testing.assert_array_equal(idx.poses.stamps_ns, ref.poses.stamps_ns)
    np.testing.assert_array_equal(idx.poses.T_world_body, ref.poses.T_world_body)
    assert [r.stamp_ns for r in idx.camera] == [r.stamp_ns for r in ref.camera]
    assert [r.stamp_ns for r in idx.lidar] == [r.stamp_ns for r in ref.lidar]
    assert idx.skipped == {}
    with open_log(path) as log:
        for r, rgb in log.read_images(log.index(build_config("tiny", None, []).source).camera):
            np.testing.assert_array_equal(rgb, expected_image(r.index))  # ordinals in log-time order
