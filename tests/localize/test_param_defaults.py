"""The sequence filter and the GNSS prior take their defaults and their settings from LocalizeConfig only."""
from __future__ import annotations

from dataclasses import replace

import pytest

from schemas.config import LocalizeConfig
from schemas.errors import ConfigError
from stages.localize.prior import PriorParams, prior_params
from stages.localize.sequence import SequenceParams
from stages.localize.window import sequence_params


def test_defaults_are_the_configs():
    lc = LocalizeConfig()
    assert sequence_params(lc) == SequenceParams()
    assert prior_params(lc) == PriorParams()
    assert (SequenceParams().search_k, SequenceParams().speed_cost, SequenceParams().reverse_cost,
            SequenceParams().evidence_per_view, PriorParams().radius_m) == (100, 0.8, 1.0, True, 50.0)


def test_every_setting_comes_through():
    lc = replace(LocalizeConfig(), sequence_jump=2.5, sequence_search_k=7, sequence_max_view_empty=0.5, sequence_reverse_cost=0.3,
                 sequence_evidence_per_view=False, prior_radius_m=30.0, prior_scale_floor_m=4.0)
    seq, prior = sequence_params(lc, 12, "causal"), prior_params(lc)
    assert (seq.window, seq.mode, seq.jump, seq.search_k, seq.max_view_empty, seq.max_band, seq.reverse_cost,
            seq.evidence_per_view) == (12, "causal", 2.5, 7, 0.5, 25, 0.3, False)
    assert (prior.radius_m, prior.scale_floor_m, prior.weight) == (30.0, 4.0, 0.1)


def test_a_gate_of_no_radius_is_refused():
    with pytest.raises(ConfigError, match=r"^localize.prior_radius_m must be > 0 m, got 0.0$"):
        prior_params(replace(LocalizeConfig(), prior_radius_m=0.0))
