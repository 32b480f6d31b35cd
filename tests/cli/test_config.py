"""Config presets, TOML form, overrides and their errors."""
from __future__ import annotations

import pytest

from pipeline.config import PRESETS, build_config, parse_overrides, preset
from schemas.config_validation import revalidated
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
    with pytest.raises(ConfigError, match=r"^--set: unknown config key 'train.epoch' \(did you mean train.epochs\?\); "
                                          r"known keys of \[train\]: augment_flip, .*, epochs, .*, weight_decay$"):
        build_config("paper", None, ["train.epoch=3"])
    with pytest.raises(ConfigError, match=r"^--set: unknown config key 'trian'.*known keys of the config: fov, keyframes"):
        build_config("paper", None, ["trian.epochs=3"])
    with pytest.raises(ConfigError, match="expected SECTION.KEY=VALUE"):
        parse_overrides(["epochs"])
    bad = tmp_path / "bad.toml"
    bad.write_text("[train\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        build_config(None, bad, [])
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        build_config("huge")


@pytest.mark.parametrize("override, message", [
    ("train.device=gpu", "train.device: got 'gpu', expected one of 'auto', 'cpu', 'cuda'"),
    ("train.loss=contrastive", "train.loss: got 'contrastive', expected one of 'lazy_triplet', 'infonce'"),
    ("train.precision=fp16", "train.precision: got 'fp16', expected one of 'fp32', 'bf16', 'auto'"),
    ("train.positive_choice=random", "train.positive_choice: got 'random', expected one of 'descriptor', 'nearest'"),
    ("train.lr_schedule=linear", "train.lr_schedule: got 'linear', expected one of 'step', 'cosine'"),
    ("model.depth_input=stem3", "model.depth_input: got 'stem3', expected one of 'replicate3', 'stem1'"),
    ("map.index=hnsw", "map.index: got 'hnsw', expected one of 'flat', 'compact'"),
    ("localize.sequence_mode=viterbi", "localize.sequence_mode: got 'viterbi', expected one of 'smooth', 'causal'"),
    ("train.epochs=many", "train.epochs: got 'many', expected an integer"),
    ("train.epochs=2.5", "train.epochs: got 2.5, expected an integer"),
    ("train.lr=fast", "train.lr: got 'fast', expected a number"),
    ("model.modality_bn=2", "model.modality_bn: got 2, expected true or false"),
    ("model.modality_bn=yes", "model.modality_bn: got 'yes', expected true or false"),
    ("source.camera_topic=5", "source.camera_topic: got 5, expected a string"),
    ("model.blocks=1,1,1", "model.blocks: got '1,1,1', expected a list, e.g. [1, 2]"),
    ("model.blocks=[1, 'a', 1]", "model.blocks[1]: got 'a', expected an integer"),
    ("train=3", "train is a section; give a table of keys, not 3"),
])
def test_each_wrong_value_is_one_line_naming_key_value_and_choices(override, message):
    with pytest.raises(ConfigError) as err:
        build_config("paper", None, [override])
    assert str(err.value) == f"--set: {message}"


def test_toml_values_are_checked_with_the_file_named(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[train]\ndevice = "gpu"\n')
    with pytest.raises(ConfigError, match=r"c.toml: train.device: got 'gpu', expected one of 'auto', 'cpu', 'cuda'$"):
        build_config(None, f, [])
    f.write_text("[train]\nepochs = 3\nlr = 1\n[model]\nblocks = [2, 2, 2]\nmodality_bn = true\n")
    cfg = build_config(None, f, [])  # an integer is a number; a list becomes the tuple
    assert (cfg.train.epochs, cfg.train.lr, cfg.model.blocks, cfg.model.modality_bn) == (3, 1.0, (2, 2, 2), True)
    assert isinstance(cfg.train.lr, float)


def test_presets_pass_their_own_types():
    for name in PRESETS:
        cfg = preset(name)
        assert revalidated(cfg, "") == cfg


def test_cli_refuses_a_wrong_choice_at_load_with_one_line(run_cli, tmp_path):
    code, out, err = run_cli("train", "--set", "train.device=gpu")
    assert code == 5 and out == ""
    assert err.strip().splitlines() == [
        "modalink: error: --set: train.device: got 'gpu', expected one of 'auto', 'cpu', 'cuda'"]
