"""Config presets, TOML form, overrides and their errors."""
from __future__ import annotations

import pytest

from pipeline.config import build_config, parse_overrides
from schemas.errors import ConfigError


def test_paper_defaults_match_the_paper():
    cfg = build_config("paper")
    assert cfg.keyframes.spacing_m == 5.0
    assert (cfg.fov.out_width, cfg.fov.out_height) == (800, 128)
    assert cfg.model.nmf_components == 16 and cfg.model.netvlad_clusters == 64
    assert cfg.model.feature_channels == 256
    assert cfg.model.descriptor_dim == 17408
    assert cfg.train.margin == 0.3 and cfg.train.positive_radius_m == 5.0 and cfg.train.lr == 1e-4


def test_toml_then_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('preset = "tiny"\n[train]\nepochs = 4\n[fov]\nout_width = 400\n')
    cfg = build_config(None, f, ["train.epochs=7", "source.camera_topic=/cam/image"])
    assert cfg.preset == "tiny" and cfg.train.epochs == 7 and cfg.fov.out_width == 400
    assert cfg.source.camera_topic == "/cam/image"


def test_bad_values_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown config key 'epoch'"):
        build_config("paper", None, ["train.epoch=3"])
    with pytest.raises(ConfigError, match=r"--set.train.epochs: expected a int, got 'many'"):
        build_config("paper", None, ["train.epochs=many"])
    with pytest.raises(ConfigError, match="expected SECTION.KEY=VALUE"):
        parse_overrides(["epochs"])
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        build_config(None, bad, [])
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        build_config("huge")
