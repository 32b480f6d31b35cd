"""Encoder structure: descriptor dims, NMF batch independence and convergence, NetVLAD normalisation."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.config import preset
from schemas.errors import ConfigError
from stages.encoder.model import DEPTH, RGB, ModaLinkNet, config_to_dict, model_config_from_dict
from stages.encoder.netvlad import NetVLAD
from stages.encoder.nmf import NMF, reconstruction_error, solve_p


def test_descriptor_dims_of_both_presets():
    torch.manual_seed(0)
    tiny = preset("tiny").model
    net = ModaLinkNet(tiny).eval()
    with torch.inference_mode():
        d = net(torch.randn(2, 3, tiny.input_height, tiny.input_width), RGB)
    assert d.shape == (2, 1536) == (2, tiny.descriptor_dim)  # (64 + 16) * 16 NetVLAD + 256 pooled
    # The paper model at a small input: the dim does not depend on the input size.
    paper = replace(preset("paper").model, input_width=64, input_height=32)
    net = ModaLinkNet(paper).eval()
    assert net.backbone.out_channels == 256
    with torch.inference_mode():
        d = net(torch.randn(1, 3, 32, 64), DEPTH)
    assert d.shape == (1, 17408) == (1, paper.descriptor_dim)  # 256*64 + 16*64
    assert torch.allclose(d.norm(dim=1), torch.ones(1), atol=1e-5)


def test_stem1_depth_input_has_its_own_first_conv():
    cfg = replace(preset("tiny").model, depth_input="stem1", input_width=64, input_height=32)
    net = ModaLinkNet(cfg).eval()
    assert tuple(net.depth_conv1.weight.shape) == (16, 1, 7, 7)
    with torch.inference_mode():
        d = net(torch.randn(2, 1, 32, 64), DEPTH)
    assert d.shape == (2, 1536)
    with pytest.raises(ConfigError, match=r"^checkpoint model_config: model.depth_input: got 'x', "
                                          r"expected one of 'replicate3', 'stem1'$"):
        model_config_from_dict(dict(config_to_dict(cfg), depth_input="x"))
    assert model_config_from_dict(config_to_dict(cfg)) == cfg  # lists in the checkpoint come back as tuples



def test_modality_batchnorm_pair_pass_normalises_each_modality_by_its_own_batch():
    """In train mode each modality's BatchNorm set sees only that modality's images and updates only its own
    running statistics; the pair pass gives what the two single-modality passes give."""
    cfg = replace(preset("tiny").model, input_width=64, input_height=32)
    torch.manual_seed(0)
    net = ModaLinkNet(cfg).train()
    rgb, depth = torch.randn(4, 3, 32, 64), 3.0 + 2.0 * torch.randn(4, 3, 32, 64)  # depth: other mean / spread
    state = {k: v.clone() for k, v in net.state_dict().items()}
    pair = net.features_pair(rgb, depth)
    after_pair = {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(state)
    alone = torch.cat([net.features(rgb, RGB), net.features(depth, DEPTH)])
    torch.testing.assert_close(pair, alone)
    for k, v in net.state_dict().items():
        torch.testing.assert_close(after_pair[k], v)
    # the first BatchNorm's two sets moved to their own modality's statistics (momentum 0.1 from 0)
    bn = net.backbone.bn1
    cam_mean, dep_mean = float(bn.running_mean.abs().mean()), float(bn.depth.running_mean.abs().mean())
    assert dep_mean > 2.0 * cam_mean
    assert int(bn.num_batches_tracked) == 1 and int(bn.depth.num_batches_tracked) == 1

def test_nmf_is_batch_independent():
    torch.manual_seed(1)
    nmf = NMF(channels=32, components=16, iterations=10)
    x = torch.relu(torch.randn(3, 32, 4, 10))
    alone = nmf(x[1:2])
    batch = nmf(x)
    assert alone.shape == (1, 16, 4, 10)
    assert torch.allclose(alone, batch[1:2], rtol=1e-5, atol=1e-6)
    # and inside a different batch
    other = nmf(torch.cat([x[1:2], torch.relu(torch.randn(2, 32, 4, 10))]))
    assert torch.allclose(alone, other[:1], rtol=1e-5, atol=1e-6)
    assert (batch >= 0).all()


def test_nmf_reconstruction_error_decreases_with_iterations():
    torch.manual_seed(2)
    Q = torch.rand(16, 64)
    A = torch.rand(2, 40, 16) @ Q + 0.01 * torch.rand(2, 40, 64)  # nearly exactly factorisable
    errors = [reconstruction_error(A, solve_p(A, Q, it), Q).sum().item() for it in (0, 1, 2, 5, 20, 100)]
    assert all(b <= a + 1e-6 for a, b in zip(errors, errors[1:]))
    assert errors[-1] < 0.25 * errors[0]
    # relative residual after 100 updates is small (the data are P Q plus 1 % noise)
    assert errors[-1] / torch.linalg.vector_norm(A, dim=(1, 2)).sum().item() < 0.05


def test_nmf_gradient_reaches_basis_and_input():
    nmf = NMF(channels=8, components=4, iterations=5)
    x = torch.rand(2, 8, 3, 3, requires_grad=True)
    nmf(x).sum().backward()
    assert x.grad.abs().sum() > 0 and nmf.basis_raw.grad.abs().sum() > 0


def test_netvlad_intra_and_final_normalisation():
    torch.manual_seed(3)
    vlad = NetVLAD(dim=12, clusters=5)
    out = vlad(torch.randn(4, 12, 3, 7))
    assert out.shape == (4, 60)
    blocks = out.reshape(4, 5, 12)
    # each intra-normalised block has norm 1/sqrt(5) after the final L2 normalisation of 5 unit blocks
    assert torch.allclose(blocks.norm(dim=2), torch.full((4, 5), 1 / np.sqrt(5)), atol=1e-5)
    assert torch.allclose(out.norm(dim=1), torch.ones(4), atol=1e-6)


def test_final_descriptor_concatenates_two_unit_vlads():
    cfg = replace(preset("tiny").model, input_width=64, input_height=32)
    net = ModaLinkNet(cfg).eval()
    with torch.inference_mode():
        feats = net.features(torch.randn(2, 3, 32, 64), RGB)
        d = net.paper_head(feats)
        a = net.vlad_features(feats)
        b = net.vlad_nmf(net.nmf(feats))
    assert torch.allclose(d, torch.cat([a, b], 1) / np.sqrt(2), atol=1e-6)
    # the full descriptor: the paper's, then the pooled part at tiny's weight (tests/encoder/test_pooled_descriptor.py)
    assert torch.allclose(net.head(feats)[:, :1280], d / np.sqrt(1 + cfg.pooled_weight ** 2), atol=1e-6)
