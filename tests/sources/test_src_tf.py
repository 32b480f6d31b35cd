"""TF buffer: chains through a common ancestor, dynamic interpolation (linear + SLERP), missing frames."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.errors import CalibrationError
from stages.sources.tf_tree import TfBuffer


def _T(t, yaw_deg=0.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def test_static_chain_camera_to_lidar_through_base_link():
    tf = TfBuffer()
    tf.add("base_link", "camera", _T([1.0, 0.0, 1.5], 90))
    tf.add("base_link", "lidar", _T([0.0, 0.0, 2.0]))
    T_cam_lidar = tf.lookup("camera", "lidar")
    # lidar origin is at base (0,0,2); in the camera frame (rotated +90 deg about z, at (1,0,1.5)):
    # p_cam = R^T (p_base - t) = Rz(-90) (-1, 0, 0.5) = (0, 1, 0.5)
    np.testing.assert_allclose(T_cam_lidar @ [0, 0, 0, 1], [0, 1, 0.5, 1], atol=1e-12)
    np.testing.assert_allclose(tf.lookup("lidar", "camera"), np.linalg.inv(T_cam_lidar), atol=1e-12)
    assert tf.chain_is_static("camera", "lidar")


def test_dynamic_edge_interpolates_translation_and_rotation():
    tf = TfBuffer()
    tf.add("base_link", "camera", _T([0.5, 0, 0]))
    tf.add("odom", "base_link", _T([0, 0, 0], 0), stamp_ns=1_000, static=False)
    tf.add("odom", "base_link", _T([10, 0, 0], 90), stamp_ns=2_000, static=False)
    T = tf.lookup("odom", "camera", 1_500)
    # halfway: base at x=5, yaw 45 deg; camera 0.5 m ahead along the base x axis
    np.testing.assert_allclose(T[:3, 3], [5 + 0.5 * np.cos(np.pi / 4), 0.5 * np.sin(np.pi / 4), 0], atol=1e-9)
    np.testing.assert_allclose(Rotation.from_matrix(T[:3, :3]).as_euler("xyz", degrees=True), [0, 0, 45], atol=1e-9)
    # outside the sampled span the edge is held
    np.testing.assert_allclose(tf.lookup("odom", "base_link", 5_000)[:3, 3], [10, 0, 0])
    many = tf.lookup_many("odom", "base_link", [1_000, 1_250, 2_000])
    np.testing.assert_allclose(many[:, 0, 3], [0, 2.5, 10])
    assert not tf.chain_is_static("odom", "camera")
    assert tf.path_to_root("camera") == ["camera", "base_link", "odom"]


def test_missing_transform_names_frames_and_known_ones():
    tf = TfBuffer()
    tf.add("base_link", "camera", np.eye(4))
    tf.add("map", "gps", np.eye(4))
    with pytest.raises(CalibrationError, match=r"no transform between frames 'velodyne' and 'camera' in /tf or /tf_static "
                                               r"\(known frames: base_link, camera, gps, map\)"):
        tf.lookup("camera", "velodyne")
    with pytest.raises(CalibrationError, match=r"no transform between frames 'gps' and 'camera'"):
        tf.lookup("camera", "gps")
