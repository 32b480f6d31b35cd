"""The pooled part of the descriptor (model.pooled_weight): layout, weighting, training, checkpoints."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pipeline.config import preset
from schemas.errors import ConfigError
from schemas.model import MODEL_CONTRACT
from stages.encoder.api import load_encoder, save_checkpoint
from stages.encoder.model import RGB, ModaLinkNet, config_to_dict, model_config_from_dict

SMALL = replace(preset("tiny").model, input_width=64, input_height=32)


def _net(weight: float, seed: int = 0) -> ModaLinkNet:
    torch.manual_seed(seed)
    return ModaLinkNet(replace(SMALL, pooled_weight=weight)).eval()


@pytest.mark.parametrize("weight", [0.5, 1.0, 2.0])
def test_pooled_vector_is_appended_with_its_weight(weight):
    net = _net(weight)
    x = torch.randn(3, 3, 32, 64)
    with torch.inference_mode():
        feats = net.features(x, RGB)
        d = net(x, RGB)
        paper = net.paper_head(feats)
        # GeM (p = 3) over the feature map, then the linear map, by hand
        g = feats.clamp(min=1e-6).pow(3).mean(dim=(2, 3)).pow(1 / 3)
        pooled = F.normalize(g @ net.pooled.proj.weight.T + net.pooled.proj.bias, dim=1)
    assert d.shape == (3, 1280 + 256) == (3, net.descriptor_dim) == (3, net.cfg.descriptor_dim)
    expected = torch.cat([paper, weight * pooled], dim=1) / (1 + weight ** 2) ** 0.5
    assert torch.allclose(d, expected, atol=1e-6)
    # the weight is the ratio of the two parts' lengths in the unit descriptor
    ratio = d[:, 1280:].norm(dim=1) / d[:, :1280].norm(dim=1)
    assert torch.allclose(ratio, torch.full((3,), weight), atol=1e-5)


def test_weight_zero_is_the_papers_descriptor_and_keys():
    net, ref = _net(0.0), _net(1.0)
    assert net.pooled is None and net.descriptor_dim == 1280
    assert not any(k.startswith("pooled.") for k in net.state_dict())
    assert sorted(k for k in ref.state_dict() if k.startswith("pooled.")) == ["pooled.proj.bias", "pooled.proj.weight"]
    x = torch.randn(2, 3, 32, 64)
    with torch.inference_mode():
        assert torch.equal(net(x, RGB), net.paper_head(net.features(x, RGB)))


def test_config_refuses_a_negative_weight_or_empty_dim():
    with pytest.raises(ConfigError, match=r"model.pooled_weight -1.0: must be >= 0"):
        replace(SMALL, pooled_weight=-1.0)
    with pytest.raises(ConfigError, match=r"model.pooled_dim 0: must be >= 1"):
        replace(SMALL, pooled_dim=0)


def test_checkpoints_round_trip_and_old_checkpoints_read_without_the_pooled_part(tmp_path):
    net = _net(1.0)
    ckpt = {"format": MODEL_CONTRACT.name, "version": str(MODEL_CONTRACT), "model_config": config_to_dict(net.cfg),
            "train_config": {}, "state_dict": net.state_dict(), "epoch": 1, "optimizer": {}, "scheduler": {},
            "metrics": {"history": []}, "shard_sets": []}
    save_checkpoint(tmp_path / "new.pt", ckpt)
    enc = load_encoder(tmp_path / "new.pt")
    rgb = np.random.default_rng(0).integers(0, 255, (2, 32, 64, 3), dtype=np.uint8)
    assert enc.descriptor_dim == 1536 and enc.encode_rgb(rgb).shape == (2, 1536)
    # a checkpoint of contract 1.0 knows no pooled fields: the paper's descriptor, as it was encoded then
    old_net = _net(0.0)
    old_cfg = {k: v for k, v in config_to_dict(old_net.cfg).items() if not k.startswith("pooled_")}
    assert model_config_from_dict(old_cfg).pooled_weight == 0
    save_checkpoint(tmp_path / "old.pt", dict(ckpt, version="1.0", model_config=old_cfg, state_dict=old_net.state_dict()))
    old = load_encoder(tmp_path / "old.pt")
    assert old.descriptor_dim == 1280
    with torch.inference_mode():
        from stages.encoder.preprocess import rgb_to_input
        want = old_net(torch.from_numpy(rgb_to_input(rgb, old_net.cfg)), RGB).numpy()
    assert np.allclose(old.encode_rgb(rgb), want, atol=1e-6)
