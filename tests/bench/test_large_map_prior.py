"""The large-map prior figures on a small synthetic index: distractors placed on a street grid, the gated
search recovers what the global search loses among look-alikes."""
from __future__ import annotations

import numpy as np

from stages.bench.large_map_prior import city_positions, prior_figures
from stages.index.faiss_index import build_index, normalise, plan_index


def test_city_grid_size_and_streets():
    rng = np.random.default_rng(0)
    xy = city_positions(40_000, np.array([100.0, -50.0]), rng)
    side = np.sqrt(40_000 * 5.0 * 100.0 / 2.0)  # ~3.2 km for 40k views at 5 m on 100 m blocks
    assert abs(np.ptp(xy[:, 0]) - side) < 10.0 and abs(np.ptp(xy[:, 1]) - side) < 10.0
    assert abs(xy[:, 0].mean() - 100.0) < 50.0 and abs(xy[:, 1].mean() + 50.0) < 50.0
    # every view lies within 3 m of a street line (x or y on the 100 m grid)
    off = np.minimum(*(np.abs(((xy[:, i] - 100.0 * (i == 0) + 50.0 * (i == 1) + side / 2) + 50) % 100 - 50) for i in (0, 1)))
    assert np.all(off <= 3.0 + 1e-6)


def test_prior_recovers_recall_lost_to_distractors():
    rng = np.random.default_rng(1)
    n_real, n_dis, dim = 200, 20_000, 32
    real = normalise(rng.standard_normal((n_real, dim)).astype(np.float32))
    dis = normalise(rng.standard_normal((n_dis, dim)).astype(np.float32))
    index = build_index(plan_index("flat", n_real + n_dis, dim), np.concatenate([real, dis]))
    real_xyz = np.stack([5.0 * np.arange(n_real), np.zeros(n_real), np.zeros(n_real)], 1)
    all_xyz = np.concatenate([real_xyz, city_positions(n_dis, real_xyz[:, :2].mean(0), rng)])
    queries = normalise(real + 0.3 * rng.standard_normal(real.shape).astype(np.float32))  # cosine ~0.5 to the true view
    r = prior_figures(index, queries, real_xyz, all_xyz, n_real, radius_m=10.0, noise_m=5.0, seed=0)
    assert r["recall_at_1_without_prior"] < 0.5
    assert r["recall_at_1_with_prior"] > r["recall_at_1_without_prior"] + 0.25  # 3 seeds: 0.69-0.75 vs 0.12-0.23
    assert r["candidates_per_gate_median"] < 200 and r["prior_used_share"] > 0.6  # 3 seeds: 0.78-0.84 (the rest: gates beaten by a look-alike)
