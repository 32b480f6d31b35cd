"""bench_encode returns consistent figures (a small config: speed is not asserted, agreement is)."""
from __future__ import annotations

from dataclasses import replace

import pytest

from pipeline.config import preset
from schemas.errors import ConfigError
from stages.bench.encode import bench_encode


def test_bench_encode_figures_and_variant_agreement():
    tiny = preset("tiny")
    small = replace(tiny, model=replace(tiny.model, input_width=64, input_height=32),
                    train=replace(tiny.train, batch_size=2, negatives=2))
    fig = bench_encode("tiny", batch=2, repeats=1, quick=True, configs={"tiny": small})
    enc = fig["encode"]
    assert fig["descriptor_dim"] == 1280 + 256 and fig["input"] == "64x32"
    assert enc["eager_fp32"]["max_abs_diff_vs_fp32"] == 0.0
    assert enc["channels_last_fp32"]["max_abs_diff_vs_fp32"] < 1e-4
    if "channels_last_bf16" in enc:  # bf16 trunk: descriptors move, but stay close on unit vectors
        assert enc["channels_last_bf16"]["max_abs_diff_vs_fp32"] < 0.1
    train = fig["train"]["tiny"]
    assert train["images_per_step"] == 2 * (2 + 2) and train["images_per_s"] > 0
    assert train["speedup_channels_last"] == pytest.approx(train["s_per_step"] / train["channels_last"]["s_per_step"])
    with pytest.raises(ConfigError, match=r"no config for preset 'paper' \(have tiny\)"):
        bench_encode("paper", configs={"tiny": small})
