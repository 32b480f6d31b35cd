"""Large-map figures at test size: real faiss, real numbers (recall, bytes), a fitted mixture."""
from __future__ import annotations

import numpy as np

from stages.bench.large_map import (RealMap, clustered_synthetic, fit_mixture, large_map_figures, real_map_recall,
                                    whiten)


def test_figures_small_flat_inner_index_is_exact():
    mix = clustered_synthetic(dim=64, clusters=16)
    f = large_map_figures(3000, mix, input_dim=1280, chunk=1000, n_queries=20)
    assert f["index"] == "PCA64,L2norm,FlatIP" and f["searched_dim"] == 64
    assert f["ann_recall_at_1_vs_flat"] == 1.0  # a flat inner index is exact
    # 3000 x 64 float32 codes + the 1280x64 PCA matrix and mean, in MB
    assert abs(f["index_mb"] - (3000 * 64 * 4 + 4 * 1280 * 64 + 4 * 1280) / 1e6) < 0.01
    assert f["query_1thread"]["p50_ms"] > 0


def test_fit_mixture_samples_look_like_the_data():
    rng = np.random.default_rng(0)
    centres = rng.standard_normal((4, 32)).astype(np.float32) * 3
    z = np.concatenate([c + 0.1 * rng.standard_normal((100, 32)).astype(np.float32) for c in centres])
    mix = fit_mixture(z, clusters=8, source="test")  # more components than clusters: k-means may split one
    assert mix.means.shape == (8, 32) and abs(mix.weights.sum() - 1) < 1e-9
    s = mix.sample(2000, np.random.default_rng(1))
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 1.0, atol=1e-5)
    # every sample is close (cosine > 0.9) to one of the data's cluster directions
    dirs = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    assert (s @ dirs.T).max(axis=1).min() > 0.9


def test_real_map_recall_flat_vs_compact_on_a_place_structured_map():
    rng = np.random.default_rng(0)
    n, d = 300, 128
    xyz = np.stack([np.arange(n) * 5.0, np.zeros(n), np.zeros(n)], 1)  # a keyframe every 5 m
    places = rng.standard_normal((n, d)).astype(np.float32)
    queries = places + 0.3 * rng.standard_normal((n, d)).astype(np.float32)
    real = RealMap(places, xyz, queries, xyz + 1.0, "synthetic@v0001", "same-traversal")
    _, z = whiten(places, 64)
    r = real_map_recall(real, fit_mixture(z), big_spec_n=30_000, train_size=3000, niter=4)
    assert r["recall_at_1_flat"] == 1.0
    assert r["compact_index"] == "PCA256,L2norm,FlatIP" or r["compact_index"].startswith("PCA")
    assert r["recall_loss_points_compact"] == 100 * (r["recall_at_1_flat"] - r["recall_at_1_compact"])
    assert r["big_index"].startswith("PCA64,L2norm,IVF692,Flat")
    assert 0.0 <= r["recall_at_1_big_index"] <= 1.0


def test_perturb_gives_the_asked_cosine():
    from stages.bench.large_map import perturb

    x = clustered_synthetic(dim=64).sample(50, np.random.default_rng(0))
    q = perturb(x, 0.8, np.random.default_rng(1))
    np.testing.assert_allclose((q * x).sum(1), 0.8, atol=1e-5)
