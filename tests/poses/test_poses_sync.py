"""Nearest-stamp camera/LiDAR pairing within a tolerance, one scan per camera frame."""
import numpy as np
import pytest

from schemas.errors import InputError
from stages.poses.sync import pair_nearest

MS = 1_000_000


def test_pairs_within_tolerance_mutual_nearest():
    cam = np.array([0, 100, 200, 300]) * MS
    lidar = np.array([10, 130, 260, 400]) * MS
    c, l = pair_nearest(cam, lidar, 50 * MS)
    # cam 2's nearest scan (260) is nearer to cam 3 (40 ms) than to cam 2 (60 ms): cam 3 gets it.
    np.testing.assert_array_equal(c, [0, 1, 3])
    np.testing.assert_array_equal(l, [0, 1, 2])
    assert c.dtype == np.int64 and l.dtype == np.int64


def test_tolerance_is_inclusive_and_drops_far_frames():
    c, l = pair_nearest(np.array([0, 1000]) * MS, np.array([50, 1051]) * MS, 50 * MS)
    np.testing.assert_array_equal(c, [0])
    np.testing.assert_array_equal(l, [0])


def test_fast_camera_uses_each_scan_once():
    cam = np.arange(0, 1000, 33) * MS + 2 * MS  # ~30 Hz, offset 2 ms
    lidar = np.arange(0, 1000, 100) * MS  # 10 Hz
    c, l = pair_nearest(cam, lidar, 50 * MS)
    assert len(np.unique(l)) == len(l) == 10
    np.testing.assert_array_equal(l, np.arange(10))
    # Each scan's partner is its nearest camera frame.
    np.testing.assert_array_equal(c, [np.argmin(np.abs(cam - s)) for s in lidar])
    assert np.abs(cam[c] - lidar[l]).max() <= 16 * MS


def test_ties_go_to_the_earlier_stamp_and_empty_inputs():
    c, l = pair_nearest(np.array([50]), np.array([0, 100]), 50)
    np.testing.assert_array_equal(l, [0])
    for cam, lidar in (([], [1, 2]), ([1, 2], [])):
        c, l = pair_nearest(np.array(cam, dtype=np.int64), np.array(lidar, dtype=np.int64), 10)
        assert c.shape == l.shape == (0,)
    c, l = pair_nearest(np.array([5, 9]), np.array([7]), 10)
    np.testing.assert_array_equal(c, [0])  # both 2 ns away: the earlier camera frame


def test_unsorted_stamps_are_refused():
    with pytest.raises(InputError, match=r"camera stamps go backwards at message 2 \(30 -> 20 ns\)"):
        pair_nearest(np.array([10, 30, 20]), np.array([10]), 5)
    with pytest.raises(InputError, match=r"LiDAR stamps go backwards at message 1"):
        pair_nearest(np.array([10]), np.array([10, 5]), 5)
