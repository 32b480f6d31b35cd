"""PooledEncoder on a local Ray cluster (2 CPU actors) and on the local executor: same descriptors."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.config import preset
from pipeline.executors import get_executor
from pipeline.executors.encode_tasks import PooledEncoder
from schemas.errors import ConfigError
from schemas.model import MODEL_CONTRACT
from stages.encoder.api import load_encoder, save_checkpoint
from stages.encoder.model import ModaLinkNet, config_to_dict


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """An untrained tiny-preset checkpoint (seeded): real weights, real file, real loader."""
    cfg = preset("tiny").model
    torch.manual_seed(0)
    net = ModaLinkNet(cfg)
    path = tmp_path_factory.mktemp("model") / "model.pt"
    save_checkpoint(path, {"format": MODEL_CONTRACT.name, "version": str(MODEL_CONTRACT),
                           "model_config": config_to_dict(cfg), "state_dict": net.state_dict()})
    return path


def _batches():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0, 40, (5, 64, 320)).astype(np.float32)
    depth[:, :10] = 0  # empty rows, as above the LiDAR's field of view
    rgb = rng.integers(0, 255, (5, 64, 320, 3), dtype=np.uint8)
    return depth, rgb


def test_ray_actor_pool_matches_local_encoder(tiny_model, ray_ex):
    depth, rgb = _batches()
    ref = load_encoder(tiny_model)
    with PooledEncoder(ray_ex, str(tiny_model), workers=2) as enc:
        assert enc.workers == 2 and enc.checksum == ref.checksum and enc.descriptor_dim == ref.descriptor_dim
        # Whole batches (the default): one call, one actor, the same forward batch -> the same bits.
        assert np.array_equal(enc.encode_depth(depth), ref.encode_depth(depth))
        got = list(enc.map("rgb", [rgb[:3], rgb[3:]]))  # pipelined over both actors
        assert np.array_equal(np.concatenate(got), np.concatenate([ref.encode_rgb(rgb[:3]), ref.encode_rgb(rgb[3:])]))
        enc.split = True  # one call spread 3 + 2 over the actors: equal up to float rounding
        got_d = enc.encode_depth(depth)
    assert got_d.shape == (5, ref.descriptor_dim)
    np.testing.assert_allclose(got_d, ref.encode_depth(depth), atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(got_d, axis=1), 1.0, atol=1e-5)


def test_local_pool_matches_inline(tiny_model):
    depth, _ = _batches()
    with PooledEncoder(get_executor("local", workers=1), str(tiny_model)) as inline:
        want = inline.encode_depth(depth)
    with PooledEncoder(get_executor("local", workers=2), str(tiny_model), split=True) as pooled:
        got = pooled.encode_depth(depth)
        with pytest.raises(ConfigError, match="unknown modality 'lidar'; choose one of: depth, rgb"):
            list(pooled.map("lidar", [depth]))
    np.testing.assert_allclose(got, want, atol=1e-5)
