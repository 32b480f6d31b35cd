"""Lazy triplet loss values, positives/negatives by position, hard-negative mining, shard streaming bound."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.config import preset
from stages.training.dataset import KeyframeStore
from stages.training.loss import lazy_triplet_loss
from stages.training.mining import (best_positive, hardest_negatives, negative_candidates, pick_negatives,
                                    place_neighbours)
from synthetic import write_drives


def test_lazy_triplet_loss_on_hand_made_descriptors():
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    p = torch.tensor([[0.6, 0.8], [0.0, 1.0]])
    n = torch.tensor([[[0.0, 1.0], [1.0, 0.0]], [[1.0, 0.0], [-1.0, 0.0]]])
    # query 0: d(q,p) = sqrt(0.8); worst negative is q itself (d = 0): 0.3 + 0.894427 - 0 = 1.194427
    # query 1: d(q,p) = 0; both negatives at sqrt(2): [0.3 - 1.414]_+ = 0
    loss = lazy_triplet_loss(q, p, n, margin=0.3)
    assert loss.item() == pytest.approx((0.3 + np.sqrt(0.8)) / 2, abs=1e-6)  # 0.597214
    # only the hardest negative counts ("lazy"): dropping the easy one leaves the value unchanged
    assert lazy_triplet_loss(q[:1], p[:1], n[:1, 1:], 0.3).item() == pytest.approx(1.194427, abs=1e-6)
    assert lazy_triplet_loss(q[:1], p[:1], n[:1, :1], 0.3).item() == 0.0  # 0.3 + 0.894 - 1.414 < 0


def test_positives_and_negatives_by_position():
    pos_m = np.array([[0, 0, 0], [4, 0, 0], [8, 0, 0], [30, 0, 0]], float)
    pos, near = place_neighbours(pos_m, 5.0, 10.0)
    assert [p.tolist() for p in pos] == [[0, 1], [0, 1, 2], [1, 2], [3]]
    assert negative_candidates(4, near[0]).tolist() == [3]
    assert negative_candidates(4, near[3]).tolist() == [0, 1, 2]


def test_mining_picks_the_hardest_negative_and_best_positive():
    db = np.array([[1, 0, 0], [0.9, 0.436, 0], [0, 1, 0], [0.8, 0, 0.6], [0, 0, 1]], np.float32)
    q = np.array([1, 0, 0], np.float32)
    # candidates exclude 0 (same place); 1 is closest (d=0.447), then 3 (d=0.632)
    assert hardest_negatives(q, db, np.array([1, 2, 3, 4]), 2).tolist() == [1, 3]
    assert best_positive(q, db, np.array([2, 3])) == 3
    rng = np.random.default_rng(0)
    negs = pick_negatives(rng, q, db, np.array([1, 2, 3, 4]), count=3, hard_fraction=0.34)
    assert negs[0] == 1 and len(set(negs.tolist())) == 3 and 0 not in negs
    # without a cache all are random but still only candidates
    negs = pick_negatives(rng, None, None, np.array([2, 4]), count=4, hard_fraction=0.5)
    assert set(negs.tolist()) <= {2, 4} and len(negs) == 4


def test_store_streams_with_a_bounded_cache(tmp_path):
    parts = write_drives(tmp_path, {"a": 0.0}, count=12, width=64, height=16)["a"]
    cfg = replace(preset("tiny").model, input_width=32, input_height=16)
    from stages.shards.writer import write_records
    from stages.shards.reader import iter_records

    # rewrite into 3 parts of 4 rows so row groups are small
    recs = list(iter_records(parts))
    for p in parts:
        p.unlink()
    parts = write_records(tmp_path / "a", recs, rows_per_part=4)
    store = KeyframeStore(parts, cfg, cache_rows=5)
    assert len(store) == 12 and store.positions_m[7, 0] == 35.0
    for i in range(12):
        kf = store.get(i)
        assert kf.rgb.shape == (16, 32, 3) and kf.depth_m.shape == (16, 32)
        assert len(store._lru) <= 5
    assert store.decoded_groups == 3
    store.get(0)
    assert store.decoded_groups == 4  # evicted, decoded again
    assert kf.K[0, 0] == pytest.approx(recs[11].K[0, 0] * 0.5)


def test_info_nce_on_hand_made_descriptors():
    import math

    import torch

    from stages.training.loss import info_nce_loss

    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    p = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    none = torch.zeros(2, 2, dtype=torch.bool)
    # logits [[1, 0], [0, 1]] / 0.5: each row and column -log(e^2 / (e^2 + 1))
    want = -math.log(math.exp(2) / (math.exp(2) + 1))
    assert abs(info_nce_loss(q, p, none, 0.5).item() - want) < 1e-6
    # the other pair lies at the same place: left out, so the loss is 0
    same = torch.tensor([[False, True], [True, False]])
    assert abs(info_nce_loss(q, p, same, 0.5).item()) < 1e-6


def test_flip_pairs_mirrors_both_images_together():
    import torch

    from tests.training.augment_reference import flip_pairs, photometric

    rgb = torch.arange(2 * 3 * 2 * 4, dtype=torch.float32).reshape(2, 3, 2, 4)
    depth = torch.arange(2 * 1 * 2 * 4, dtype=torch.float32).reshape(2, 1, 2, 4)
    r, d = flip_pairs(rgb, depth, np.random.default_rng(0), 0.5)
    flipped = [bool(torch.equal(r[i], rgb[i].flip(2))) for i in range(2)]
    assert flipped == [bool(torch.equal(d[i], depth[i].flip(2))) for i in range(2)]
    assert flipped == [False, True]  # seed 0 draws 0.64, 0.27: the second pair is mirrored
    assert torch.equal(photometric(rgb, np.random.default_rng(0), 0.0), rgb)
    out = photometric(torch.zeros(4, 3, 2, 2), np.random.default_rng(0), 1.0)
    assert out.shape == (4, 3, 2, 2) and not torch.equal(out[0], out[1])  # per-image jitter


def test_cast_shadows_darkens_bands_only():
    import torch

    from stages.training.augment import _MEAN, _STD
    from tests.training.augment_reference import cast_shadows

    grey = torch.from_numpy(((np.full((3, 1, 1), 0.8, np.float32) - _MEAN[0]) / _STD[0]))
    rgb = grey.expand(6, 3, 16, 32).clone()
    out = cast_shadows(rgb, np.random.default_rng(1), 0.5)
    assert torch.equal(cast_shadows(rgb, np.random.default_rng(1), 0.0), rgb)
    u = out * torch.from_numpy(_STD) + torch.from_numpy(_MEAN)  # back to [0, 1]
    changed = (u < 0.8 - 1e-4).any(dim=(1, 2, 3))
    assert 0 < int(changed.sum()) < 6  # about half the images get shadows
    assert float(u.min()) >= 0.8 * 0.35 ** 3 - 1e-4 and float(u.max()) <= 0.8 + 1e-4  # only darker, bounded
    dark = (u[:, 0] < 0.8 - 1e-4)
    assert torch.equal(dark, (u[:, 1] < 0.8 - 1e-4))  # the same band on every channel


def test_relight_scales_whole_columns_within_bounds():
    import torch

    from stages.training.augment import _MEAN, _STD
    from tests.training.augment_reference import relight_facades

    grey = torch.from_numpy(((np.full((3, 1, 1), 0.5, np.float32) - _MEAN[0]) / _STD[0]))
    rgb = grey.expand(8, 3, 16, 64).clone()
    assert torch.equal(relight_facades(rgb, np.random.default_rng(0), 0.0), rgb)
    out = relight_facades(rgb, np.random.default_rng(2), 1.0)
    u = (out * torch.from_numpy(_STD) + torch.from_numpy(_MEAN)).numpy()
    gain = u[:, 0, 0, :] / 0.5  # (B, W)
    np.testing.assert_allclose(u, np.broadcast_to(0.5 * gain[:, None, None, :], u.shape), atol=1e-5)  # same on rows, channels
    assert gain.min() >= 0.55 - 1e-4 and gain.max() <= 1.45 + 1e-4
    assert all(np.ptp(g) > 0.05 for g in gain)  # every image got at least two different segments


def test_augmented_camera_input_equals_the_three_augmentations_in_a_row():
    import torch

    from pipeline.config import preset
    from stages.encoder.preprocess import rgb_to_input
    from stages.training.augment import augmented_camera_input
    from tests.training.augment_reference import cast_shadows, photometric, relight_facades

    mc = replace(preset("tiny").model, input_width=48, input_height=16)
    raw = np.random.default_rng(5).integers(0, 256, (6, 16, 48, 3), dtype=np.uint8)
    for strength, shadow, relight in [(1.0, 0.6, 0.6), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 1.0)]:
        r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
        x = torch.from_numpy(rgb_to_input(raw, mc))
        want = relight_facades(cast_shadows(photometric(x, r1, strength), r1, shadow), r1, relight)
        got = augmented_camera_input(raw, r2, strength, shadow, relight)
        assert got.shape == (6, 3, 16, 48) and got.dtype == torch.float32
        assert float((got - want).abs().max()) < 1e-4, (strength, shadow, relight)
        assert r1.random() == r2.random()  # the same draws, in the same order
    assert not torch.equal(augmented_camera_input(raw, np.random.default_rng(3), 1.0, 0.6, 0.6), torch.from_numpy(rgb_to_input(raw, mc)))


def test_shadow_gain_covers_exactly_the_band_pixels():
    from stages.training.augment import _shadow_gain

    b, h, w = 5, 12, 40
    for seed in range(4):
        gain = _shadow_gain(np.random.default_rng(seed), b, h, w, 0.7)[:, 0]
        # the same draws, then each band as a dense mask (the definition in cast_shadows' docstring)
        rng = np.random.default_rng(seed)
        sel = np.flatnonzero(rng.random(b) < 0.7)
        counts = rng.integers(1, 4, len(sel))
        nb = int(counts.sum())
        x0, slant = rng.uniform(-0.5, 1.5, nb) * w, rng.uniform(-4.0, 4.0, nb)
        half = rng.uniform(0.05, 0.5, nb) * w / 2
        top, dark = rng.uniform(0.0, 0.8, nb) * h, rng.uniform(0.35, 0.7, nb)
        want = np.ones((b, h, w))
        yy, xx = np.mgrid[0:h, 0:w]
        for k, img in enumerate(np.repeat(sel, counts)):
            band = (np.abs(xx - (x0[k] + slant[k] * (yy - h))) < half[k]) & (yy > top[k])
            want[img][band] *= dark[k]
        np.testing.assert_allclose(gain, want, rtol=1e-5)
    assert _shadow_gain(np.random.default_rng(0), b, h, w, 0.0) is None

