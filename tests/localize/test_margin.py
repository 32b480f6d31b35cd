"""The margin of a ranked list: best score over the best score more than the radius away."""
from __future__ import annotations

import numpy as np
import pytest

from stages.localize.margin import match_margins

# map rows along x every 5 m
POS = np.stack([5.0 * np.arange(20), np.zeros(20), np.zeros(20)], axis=1)


def test_rival_is_the_first_listed_match_beyond_the_radius():
    ids = np.array([[2, 3, 7, 1], [2, 3, 1, -1], [2, -1, -1, -1], [-1, -1, -1, -1], [10, 11, 14, 15]])
    scores = np.array([[0.9, 0.85, 0.6, 0.5], [0.9, 0.8, 0.7, 0], [0.9, 0, 0, 0], [0, 0, 0, 0], [0.7, 0.6, 0.55, 0.2]])
    m = match_margins(POS, scores, ids, 20.0)
    assert m[0] == pytest.approx(0.3)  # row 3 is 5 m from the best (same place), row 7 is 25 m: the rival
    assert m[1] == pytest.approx(0.2)  # no rival listed: the last listed match, a lower bound
    assert m[2] == 0.0 and np.isnan(m[3])
    assert m[4] == pytest.approx(0.5)  # rows 11, 14 are within 20 m of row 10; row 15 is 25 m away
    assert match_margins(POS, scores, ids, 2.0)[4] == pytest.approx(0.1)  # a tighter radius: row 11 is a rival
    assert match_margins(POS, np.zeros((0, 3)), np.zeros((0, 3), np.int64), 20.0).shape == (0,)


def test_margin_uses_horizontal_distance():
    pos = POS.copy()
    pos[1, 2] = 50.0  # row 1 directly above row 0: the same place
    m = match_margins(pos, np.array([[0.9, 0.8, 0.1]]), np.array([[0, 1, 9]]), 20.0)
    assert m[0] == pytest.approx(0.8)


def test_radius_must_be_positive():
    from schemas.config import LocalizeConfig
    from schemas.errors import ConfigError

    with pytest.raises(ConfigError, match="margin_radius_m"):
        LocalizeConfig(margin_radius_m=0.0)
