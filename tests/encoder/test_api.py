"""Encoder API: checkpoint round trip, input resizing, torchvision key compatibility, refusals."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.config import preset
from schemas.errors import ConfigError, InputError, SchemaVersionError
from schemas.model import MODEL_CONTRACT
from stages.encoder.api import load_encoder, save_checkpoint
from stages.encoder.model import DEPTH, RGB, ModaLinkNet, config_to_dict
from stages.encoder.preprocess import depth_to_input, depth_to_unit, resize_depth_min, rgb_to_input
from stages.encoder.resnet import ResNetTrunk, load_backbone_weights
from stages.io.atomic import sha256_file

CFG = replace(preset("tiny").model, input_width=64, input_height=32)


def _checkpoint(net: ModaLinkNet, **extra) -> dict:
    ckpt = {"format": "modalink.model", "version": str(MODEL_CONTRACT), "model_config": config_to_dict(net.cfg),
            "train_config": {}, "state_dict": net.state_dict(), "epoch": 3, "optimizer": {}, "scheduler": {},
            "metrics": {"history": []}, "shard_sets": []}
    ckpt.update(extra)
    return ckpt


def test_checkpoint_round_trip_gives_the_same_descriptors(tmp_path):
    torch.manual_seed(0)
    net = ModaLinkNet(CFG).eval()
    path = tmp_path / "model.pt"
    checksum = save_checkpoint(path, _checkpoint(net))
    enc = load_encoder(path)
    assert enc.checksum == checksum == sha256_file(path)
    assert enc.descriptor_dim == 1280 + 256 and enc.config == CFG and enc.manifest["epoch"] == 3
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (3, 32, 64, 3), dtype=np.uint8)
    depth = rng.uniform(0, 40, (3, 32, 64)).astype(np.float32)
    depth[:, :5] = 0
    with torch.inference_mode():
        want_rgb = net(torch.from_numpy(rgb_to_input(rgb, CFG)), RGB).numpy()
        want_depth = net(torch.from_numpy(depth_to_input(depth, CFG)), DEPTH).numpy()
    got_rgb, got_depth = enc.encode_rgb(rgb), enc.encode_depth(depth)
    assert got_rgb.dtype == np.float32 and got_rgb.shape == (3, 1280 + 256)
    np.testing.assert_allclose(got_rgb, want_rgb, atol=1e-5)
    np.testing.assert_allclose(got_depth, want_depth, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(got_depth, axis=1), 1.0, atol=1e-5)
    # one image alone gives the same descriptor as inside the batch (eval mode, per-image NMF)
    np.testing.assert_allclose(enc.encode_rgb(rgb[1:2])[0], got_rgb[1], atol=1e-5)
    # any input size is resized to the model's: a 2x image gives a close descriptor
    big = np.repeat(np.repeat(rgb, 2, axis=1), 2, axis=2)
    np.testing.assert_allclose(enc.encode_rgb(big), got_rgb, atol=1e-5)
    # the bf16 trunk stays close to fp32 on unit descriptors
    fast = load_encoder(path, precision="bf16")
    assert fast.precision == "bf16"
    assert np.abs(fast.encode_rgb(rgb) - got_rgb).max() < 0.05
    with pytest.raises(ConfigError, match=r"encoder precision 'fp16': choose one of fp32, bf16, auto"):
        load_encoder(path, precision="fp16")


def test_load_encoder_refusals(tmp_path):
    with pytest.raises(InputError, match=r"model checkpoint .*nope.pt not found; train one with `modalink train`"):
        load_encoder(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(InputError, match=r"bad.pt: not a readable model checkpoint"):
        load_encoder(bad)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(InputError, match=r"other.pt: not a modalink model checkpoint"):
        load_encoder(other)
    newer = tmp_path / "newer.pt"
    save_checkpoint(newer, _checkpoint(ModaLinkNet(CFG), version="3.0"))
    with pytest.raises(SchemaVersionError, match=r"modalink.model version 3.0 is newer than this modalink supports \(2.0\)"):
        load_encoder(newer)


def _torchvision_resnet34_state() -> dict[str, torch.Tensor]:
    """Key names and shapes exactly as torchvision.models.resnet34().state_dict() has them."""
    state: dict[str, torch.Tensor] = {}

    def bn(prefix: str, ch: int) -> None:
        state[f"{prefix}.weight"] = torch.rand(ch)
        state[f"{prefix}.bias"] = torch.rand(ch)
        state[f"{prefix}.running_mean"] = torch.rand(ch)
        state[f"{prefix}.running_var"] = torch.rand(ch) + 0.5
        state[f"{prefix}.num_batches_tracked"] = torch.tensor(7)

    state["conv1.weight"] = torch.randn(64, 3, 7, 7)
    bn("bn1", 64)
    in_ch = 64
    for layer, (n, ch) in enumerate(zip((3, 4, 6, 3), (64, 128, 256, 512)), start=1):
        for b in range(n):
            p = f"layer{layer}.{b}"
            state[f"{p}.conv1.weight"] = torch.randn(ch, in_ch if b == 0 else ch, 3, 3)
            bn(f"{p}.bn1", ch)
            state[f"{p}.conv2.weight"] = torch.randn(ch, ch, 3, 3)
            bn(f"{p}.bn2", ch)
            if b == 0 and layer > 1:
                state[f"{p}.downsample.0.weight"] = torch.randn(ch, in_ch, 1, 1)
                bn(f"{p}.downsample.1", ch)
        in_ch = ch
    state["fc.weight"] = torch.randn(1000, 512)
    state["fc.bias"] = torch.randn(1000)
    return state


def test_torchvision_resnet34_weights_load_strictly(tmp_path):
    state = _torchvision_resnet34_state()
    f = tmp_path / "resnet34.pth"
    torch.save(state, f)
    trunk = ResNetTrunk(64, (3, 4, 6))
    ignored = load_backbone_weights(trunk, f)
    assert len(ignored) == sum(1 for k in state if k.startswith(("layer4.", "fc."))) == 44
    own = trunk.state_dict()
    assert len(own) == len(state) - 44 == 174
    assert torch.equal(own["layer3.5.conv2.weight"], state["layer3.5.conv2.weight"])
    assert torch.equal(own["layer2.0.downsample.1.running_var"], state["layer2.0.downsample.1.running_var"])
    with pytest.raises(InputError, match=r"weights do not fit this backbone \(0 missing, 0 unexpected, 145 wrong-shape keys, e.g. .bn1.bias."):
        load_backbone_weights(ResNetTrunk(16, (3, 4, 6)), f)
    with pytest.raises(InputError, match=r"backbone weights .*absent.pth not found"):
        load_backbone_weights(trunk, tmp_path / "absent.pth")


def test_depth_resize_takes_min_of_valid_and_maps_inverted():
    d = np.array([[0, 4, 0, 0], [8, 6, 0, 0]], np.float32)
    out = resize_depth_min(d, 2, 1)
    np.testing.assert_array_equal(out, [[4.0, 0.0]])  # min of valid {4, 8, 6}; the empty cell stays 0
    cfg = replace(CFG, depth_min_m=0.0, depth_max_m=80.0)
    np.testing.assert_allclose(depth_to_unit(np.array([0.0, 20.0, 80.0, 200.0], np.float32), cfg), [0.0, 0.75, 0.0, 0.0])
    x = depth_to_input(np.full((1, 32, 64), 20.0, np.float32), cfg)
    assert x.shape == (1, 3, 32, 64)
    np.testing.assert_allclose(x[0, :, 0, 0], (0.75 - 0.449) / 0.226, atol=1e-3)


def test_rgb_input_is_imagenet_normalised_channels_first():
    rgb = np.zeros((2, 32, 64, 3), np.uint8)
    rgb[0, :, :, 0] = 255  # red
    rgb[1, 5, 7] = (0, 128, 255)
    x = rgb_to_input(rgb, CFG)
    assert x.shape == (2, 3, 32, 64) and x.dtype == np.float32 and x.flags["C_CONTIGUOUS"]
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    np.testing.assert_allclose(x[0, :, 3, 3], (np.array([1.0, 0.0, 0.0]) - mean) / std, atol=1e-6)
    np.testing.assert_allclose(x[1, :, 5, 7], (np.array([0.0, 128 / 255, 1.0]) - mean) / std, atol=1e-6)
    # another size is area-resized first: a uniform image stays uniform
    big = np.full((1, 64, 128, 3), 51, np.uint8)
    np.testing.assert_allclose(rgb_to_input(big, CFG)[0, :, 10, 10], (0.2 - mean) / std, atol=1e-6)
