"""The keyframe rule: first frame, then >= spacing since the LAST keyframe."""
import numpy as np
import pytest

from schemas.errors import ConfigError, InputError
from stages.poses.keyframes import drive_length_m, select_keyframes


def test_uniform_motion():
    np.testing.assert_array_equal(select_keyframes(np.arange(13.0), 5.0), [0, 5, 10])
    assert select_keyframes(np.arange(13.0), 5.0).dtype == np.int64


def test_measured_from_last_keyframe_not_from_start():
    # Multiples of 5 from the start would give [0, 1, 2, 4]; since-the-last-keyframe gives:
    np.testing.assert_array_equal(select_keyframes(np.array([0, 6, 10.5, 11.5, 16.0]), 5.0), [0, 1, 3])


def test_stop_and_go():
    d = np.array([0, 2, 4.9, 4.9, 4.9, 5.0, 5.0, 7, 9.9, 10.1, 12])
    np.testing.assert_array_equal(select_keyframes(d, 5.0), [0, 5, 9])


def test_float_sums_do_not_skip_exact_spacing():
    d = np.concatenate([[0.0], np.cumsum(np.full(100, 0.1))])
    assert d[50] < 5.0  # 0.1 summed 50 times lands a hair below 5
    np.testing.assert_array_equal(select_keyframes(d, 5.0), [0, 50, 100])


def test_short_and_empty_drives():
    np.testing.assert_array_equal(select_keyframes(np.array([0.0, 1.0, 4.99]), 5.0), [0])
    assert select_keyframes(np.zeros(0), 5.0).shape == (0,)
    assert drive_length_m(np.array([2.0, 3.0, 9.5])) == 7.5
    assert drive_length_m(np.array([2.0])) == 0.0


def test_bad_inputs():
    with pytest.raises(ConfigError, match=r"keyframes.spacing_m must be > 0, got 0"):
        select_keyframes(np.arange(3.0), 0)
    with pytest.raises(InputError, match=r"travelled distance decreases at frame 2; it must be cumulative"):
        select_keyframes(np.array([0, 2, 1.0]), 5.0)
    with pytest.raises(InputError, match=r"travelled distance is not finite at frame 1"):
        select_keyframes(np.array([0, np.nan]), 5.0)
