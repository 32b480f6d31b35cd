"""The smoother's derived window: frames covering 20 keyframe spacings of travel at 10 m/s."""
from __future__ import annotations

import numpy as np
import pytest

from schemas.config import LocalizeConfig
from stages.localize.sequence import SequenceParams, filter_matches, map_chains
from stages.localize.prior import prior_params
from stages.localize.window import (
    DERIVED,
    derived_window,
    median_interval_s,
    sequence_params,
)


def _stamps(rate_hz: float, n: int = 50, jitter: float = 0.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz + rng.uniform(-jitter, jitter, n) / rate_hz
    return (1e18 + 1e9 * t).astype(np.int64)


def test_window_covers_the_same_road_at_any_frame_rate():
    assert derived_window(_stamps(2.0), 5.0).frames == 20  # 100 m at 10 m/s = 10 s = 20 frames at 2 Hz
    assert derived_window(_stamps(10.0), 5.0).frames == 100  # KITTI's 10 Hz: the same 10 s
    assert derived_window(_stamps(1.0), 5.0).frames == 10  # --every 2 on a 2 Hz log
    assert derived_window(_stamps(2.0), 10.0).frames == 40  # sparser keyframes: a longer stretch of road
    c = derived_window(_stamps(10.0, jitter=0.2), 5.83, keyframes=10, typical_speed_mps=15.0)
    assert c.frames == round(10 * 5.83 / 15.0 * 10.0) and c.query_rate_hz == pytest.approx(10.0, rel=0.05)
    assert c.spacing_m == 5.83


def test_window_edge_cases():
    assert median_interval_s(np.array([5, 5, 5])) is None
    assert derived_window(np.array([7]), 5.0).frames == 20  # one query: nothing to smooth, the nominal window
    assert derived_window(_stamps(1000.0), 5.0).frames == 2000  # bounded
    assert derived_window(_stamps(0.01), 5.0).frames == 2  # at least two frames of memory
    # unsorted stamps: the interval is measured in time order
    assert derived_window(_stamps(2.0)[::-1].copy(), 5.0).frames == 20


def test_sequence_params_from_config():
    lc = LocalizeConfig()
    assert lc.sequence_window == DERIVED  # smoothing is the default, the window derived
    p = sequence_params(lc)
    assert (p.window, p.mode, p.window_keyframes, p.typical_speed_mps, p.jump) == (-1, "smooth", 20.0, 10.0, 8.0)
    assert prior_params(lc).sequence_jump == 4.0  # with the GNSS prior on, leaving the chain costs less
    assert sequence_params(lc, 0) is None and sequence_params(lc, 7, "causal").window == 7


def test_the_filter_refuses_an_underived_window():
    ch = map_chains(np.array(["a"] * 3), np.arange(3), np.zeros((3, 3)), gap=2)
    with pytest.raises(ValueError, match="sequence window -1: derive it first"):
        filter_matches(np.zeros((2, 1), np.int64), np.ones((2, 1), np.float32), np.array([0, 1]), ch,
                       SequenceParams(window=-1))
