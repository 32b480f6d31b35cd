"""Pose sources other than Odometry: a dynamic /tf chain, PoseStamped, NavSatFix (+ Imu or heading from motion)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fixtures_logs import (index_log, T0_NS, T_BASE_CAM, body_pose, drive_messages, imu_msg, navsatfix_msg, pose_stamped_msg,
                           store_for, tf_msg, transform_stamped, write_messages_mcap)
from schemas.errors import InputError

STORE = store_for(False)


_index = index_log


def test_poses_from_dynamic_tf_chain(tmp_path):
    msgs = drive_messages(n_frames=5, with_odom=False)
    for j in range(11):
        s = T0_NS + j * 50_000_000
        msgs.append(("/tf", "tf2_msgs/msg/TFMessage", s, tf_msg(STORE, [
            transform_stamped(STORE, False, s, "odom", "base_link", body_pose(j * 0.05, 4.0))])))
    s = T0_NS
    msgs.append(("/tf", "tf2_msgs/msg/TFMessage", s, tf_msg(STORE, [
        transform_stamped(STORE, False, s, "map", "odom", body_pose(0, 0) @ np.diag([1, 1, 1, 1.0]))])))
    msgs.sort(key=lambda m: m[2])
    idx = _index(write_messages_mcap(tmp_path / "tf.mcap", msgs))
    p = idx.poses
    assert (p.world_frame, p.body_frame, p.source) == ("map", "base_link", "/tf")
    assert p.stamps_ns.size == 11
    np.testing.assert_allclose(p.T_world_body[:, 0, 3], 4.0 * np.arange(11) * 0.05, atol=1e-9)
    np.testing.assert_allclose(idx.T_body_cam, T_BASE_CAM, atol=1e-12)
    assert idx.calibration_source == "/tf_static"


def test_poses_from_pose_stamped_use_base_link(tmp_path):
    msgs = drive_messages(n_frames=4, with_odom=False)
    for j in range(8):
        s = T0_NS + j * 50_000_000
        msgs.append(("/pose", "geometry_msgs/msg/PoseStamped", s, pose_stamped_msg(STORE, False, s, body_pose(j * 0.05, 2.0))))
    msgs.sort(key=lambda m: m[2])
    idx = _index(write_messages_mcap(tmp_path / "ps.mcap", msgs))
    assert (idx.poses.world_frame, idx.poses.body_frame, idx.poses.source) == ("map", "base_link", "/pose")
    np.testing.assert_allclose(idx.poses.T_world_body[-1, 0, 3], 0.7, atol=1e-12)
    np.testing.assert_allclose(idx.T_body_cam, T_BASE_CAM, atol=1e-12)


def _gps_msgs(with_imu: bool):
    msgs = drive_messages(n_frames=4, with_odom=False)
    msgs.append(("/tf_static", "tf2_msgs/msg/TFMessage", T0_NS, tf_msg(STORE, [
        transform_stamped(STORE, False, T0_NS, "base_link", "gps", np.eye(4))])))
    # heading north: latitude grows 1e-5 deg (~1.11 m) per fix
    for j in range(6):
        s = T0_NS + j * 100_000_000
        msgs.append(("/fix", "sensor_msgs/msg/NavSatFix", s, navsatfix_msg(STORE, False, s, 49.0 + 1e-5 * j, 8.4, 110.0)))
        if with_imu:
            msgs.append(("/imu", "sensor_msgs/msg/Imu", s, imu_msg(STORE, False, s,
                                                                   Rotation.from_euler("z", 80, degrees=True).as_matrix())))
    s = T0_NS + 650_000_000
    msgs.append(("/fix", "sensor_msgs/msg/NavSatFix", s, navsatfix_msg(STORE, False, s, 0.0, 0.0, 0.0, status=-1)))
    msgs.sort(key=lambda m: m[2])
    return msgs


@pytest.mark.parametrize("with_imu", [False, True])
def test_poses_from_navsatfix(tmp_path, with_imu):
    idx = _index(write_messages_mcap(tmp_path / "gps.mcap", _gps_msgs(with_imu)))
    p = idx.poses
    assert (p.world_frame, p.body_frame) == ("enu", "gps")
    assert p.stamps_ns.size == 6 and idx.skipped == {"pose_no_fix": 1}
    np.testing.assert_allclose(p.T_world_body[:, 0, 3], 0, atol=1e-3)
    np.testing.assert_allclose(np.diff(p.T_world_body[:, 1, 3]), 1.112, atol=2e-3)
    yaw = Rotation.from_matrix(p.T_world_body[0, :3, :3]).as_euler("xyz", degrees=True)[2]
    assert abs(yaw - (80.0 if with_imu else 90.0)) < 0.1
    assert ("no orientation source" in " ".join(idx.warnings)) == (not with_imu)
    np.testing.assert_allclose(idx.T_body_cam, T_BASE_CAM, atol=1e-12)


def test_pose_topic_flag_must_name_a_pose_topic(tmp_path):
    path = write_messages_mcap(tmp_path / "gps.mcap", _gps_msgs(False))
    with pytest.raises(InputError, match=r"gps.mcap: --pose-topic /camera/camera_info is not a pose topic .*candidates: /fix$"):
        _index(path, pose_topic="/camera/camera_info")
