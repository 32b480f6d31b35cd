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
            SequenceParams().view_share, PriorParams().radius_m) == (100, 0.8, 1.0, 0.5, 50.0)


def test_every_setting_comes_through():
    lc = replace(LocalizeConfig(), sequence_jump=2.5, sequence_search_k=7, sequence_max_view_empty=0.5, sequence_reverse_cost=0.3,
                 sequence_view_share=0.25, sequence_substeps=2, prior_radius_m=30.0, prior_scale_floor_m=4.0)
    seq, prior = sequence_params(lc, 12, "causal"), prior_params(lc)
    assert (seq.window, seq.mode, seq.jump, seq.search_k, seq.max_view_empty, seq.max_band, seq.reverse_cost,
            seq.view_share, seq.substeps) == (12, "causal", 2.5, 7, 0.5, 25, 0.3, 0.25, 2)
    assert (prior.radius_m, prior.scale_floor_m, prior.weight) == (30.0, 4.0, 0.1)


def test_a_gate_of_no_radius_is_refused():
    with pytest.raises(ConfigError, match=r"^localize.prior_radius_m 0.0: give a radius > 0 m$"):
        prior_params(replace(LocalizeConfig(), prior_radius_m=0.0))  # refused as the config is made


def test_a_view_share_outside_0_1_is_refused(run_cli):
    with pytest.raises(ConfigError, match=r"localize.sequence_view_share 1.5: give a weight in \[0, 1\]"):
        LocalizeConfig(sequence_view_share=1.5)
    code, _out, err = run_cli("config", "--set", "localize.sequence_view_share=-0.1")
    assert code != 0 and "localize.sequence_view_share -0.1" in err and "Traceback" not in err


def test_substeps_outside_1_16_are_refused(run_cli):
    assert SequenceParams().substeps == LocalizeConfig().sequence_substeps == 3
    for bad in (0, 17):
        with pytest.raises(ConfigError, match=rf"^localize.sequence_substeps {bad}: give an integer"):
            LocalizeConfig(sequence_substeps=bad)
    code, _out, err = run_cli("config", "--set", "localize.sequence_substeps=0")
    assert code != 0 and "localize.sequence_substeps 0" in err and "Traceback" not in err
