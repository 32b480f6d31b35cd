"""The prior's pieces on synthetic arrays: the soft cost, the fallbacks, and a multipath jump under the
sequence smoother (the path keeps to the true place)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas.map import MapManifest
from stages.index.faiss_index import build_index, normalise, plan_index
from stages.index.loaded import LoadedMap
from stages.localize.prior import (PriorParams, QueryPrior, columns_with_prior, fuse, gate_rejected, gated_index,
                                   outlier_fixes)
from stages.localize.run import QueryPlan, result_columns
from stages.localize.sequence import SequenceParams


def _prior(xyz, scale=10.0, radius=50.0):
    xyz = np.asarray(xyz, float)
    q = len(xyz)
    return QueryPrior(xyz=xyz, radius_m=np.full(q, radius), usable=np.ones(q, bool), scale_m=np.full(q, scale))


def test_soft_cost_prefers_near_views_but_is_no_wall():
    pos = np.array([[0.0, 0, 0], [30.0, 0, 0], [500.0, 0, 0]])
    p = _prior([[0.0, 0, 0]])
    gated = (np.array([[0.50, 0.55]], np.float32), np.array([[0, 1]]))
    glob = (np.array([[0.60, 0.55]], np.float32), np.array([[2, 1]]))
    s, i = fuse(*glob, *gated, pos, p, np.array([True]), PriorParams(weight=0.1), k=3)
    assert i[0].tolist() == [0, 2, 1]  # the near view first; the 30 m and 500 m ones stay, at the capped cost
    np.testing.assert_allclose(s[0], [0.50, 0.60 - 0.4, 0.55 - 0.4], atol=1e-6)
    # a much better match 30 m away (a multipath jump) still wins: the cost is capped, not a wall
    gated = (np.array([[0.50, 0.95]], np.float32), np.array([[0, 1]]))
    s, i = fuse(*glob, *gated, pos, p, np.array([True]), PriorParams(weight=0.1), k=3)
    assert i[0, 0] == 1
    # a row without the prior keeps the global list as it was
    s, i = fuse(*glob, *gated, pos, p, np.array([False]), PriorParams(), k=2)
    assert i[0].tolist() == [2, 1] and s[0].tolist() == glob[0][0].tolist()


def test_fallbacks():
    params = PriorParams(fallback_margin=0.2)
    glob = np.array([[0.9], [0.9], [0.9]], np.float32)
    gated = np.array([[0.8], [0.6], [-np.inf]], np.float32)
    assert gate_rejected(glob, gated, params).tolist() == [False, True, True]
    p = _prior([[0.0, 0, 0], [0.0, 0, 0]])
    p = _prior([[0.0, 0, 0]] * 3, scale=10.0)
    far, doubted = outlier_fixes(p, np.array([[15.0, 0, 0], [60.0, 0, 0], [120.0, 0, 0]]), params)
    assert far.tolist() == [False, False, True] and doubted.tolist() == [False, True, False]


def _street(n=80, dim=64, seed=0):
    """A map of n keyframes 5 m apart along x whose descriptors are noisy copies of a few prototypes."""
    rng = np.random.default_rng(seed)
    proto = normalise(rng.standard_normal((4, dim)).astype(np.float32))
    desc = normalise(proto[np.arange(n) % 4] + 0.35 * rng.standard_normal((n, dim)).astype(np.float32))
    pose = np.zeros((n, 7))
    pose[:, 0] = 5.0 * np.arange(n)
    pose[:, 6] = 1.0
    index = build_index(plan_index("flat", n, dim), desc)
    m = MapManifest(name="street", version="v0001", created_utc="", model_name="m", model_checksum="x", model_config={},
                    preset="", descriptor_dim=dim, index={}, keyframe_count=n, drives=["d0"], world_frame="map", fov={},
                    shard_sets={}, shard_set_sha256={}, fingerprint="")
    lmap = LoadedMap(folder=Path("."), manifest=m, spec=None, index=index, drive=np.array(["d0"] * n, object),
                     keyframe_index=np.arange(n, dtype=np.int32), stamp_ns=np.arange(n, dtype=np.int64), pose=pose)
    return lmap, desc, rng


def test_multipath_jump_does_not_throw_the_smoothed_path_away():
    lmap, desc, rng = _street()
    truth = np.arange(10, 70)  # the car passes one keyframe per query
    q = normalise(desc[truth] + 0.9 * rng.standard_normal(desc[truth].shape).astype(np.float32))
    k = 40
    g_s, g_i = lmap.search(q, k)
    gnss = lmap.positions[truth] + rng.normal(0, 3.0, (len(truth), 3)) * [1, 1, 0]
    gnss[25:31, 1] += 30.0  # a 30 m multipath jump for 6 queries
    prior = _prior(gnss, scale=10.0, radius=50.0)
    gated = gated_index(lmap).search(q, prior.xyz, prior.radius_m, k)
    T = np.repeat(np.eye(4)[None], len(truth), 0)
    T[:, :3, 3] = lmap.positions[truth]
    plan = QueryPlan(drive="q", cam_idx=np.arange(len(truth)), stamps_ns=np.arange(len(truth)) * 500_000_000,
                     T_world_cam_gt=T)
    seq = SequenceParams(window=20, jump=4.0, search_k=k, step_cost=0.05, speed_cost=0.0, speed_window=10, mode="smooth")
    cols = columns_with_prior(plan, lmap, g_s, g_i, gated, prior, PriorParams(), seq, 10, result_columns)
    err = np.asarray(cols["error_m"])
    image_err = np.asarray(cols["image_error_m"])
    noprior_err = np.asarray(cols["noprior_error_m"])
    assert (noprior_err <= 10).mean() < 0.6  # the images alone confuse the look-alike places
    assert (image_err <= 10).mean() > (noprior_err <= 10).mean() + 0.2
    # the smoothed path keeps to the street through the jump (12 seeds: recall@1 0.88-1.0, jump errors <= 25 m;
    # the images alone are up to 265 m off there)
    assert (err <= 10).mean() >= 0.85 and np.median(err) <= 5.0
    assert np.all(err[25:31] <= 30.0)


def test_the_prior_path_smooths_with_its_own_jump_cost():
    lmap, desc, rng = _street()
    truth = np.arange(10, 40)
    q = normalise(desc[truth] + 0.9 * rng.standard_normal(desc[truth].shape).astype(np.float32))
    g_s, g_i = lmap.search(q, 20)
    prior = _prior(lmap.positions[truth], scale=10.0, radius=50.0)
    gated = gated_index(lmap).search(q, prior.xyz, prior.radius_m, 20)
    plan = QueryPlan(drive="q", cam_idx=np.arange(len(truth)), stamps_ns=np.arange(len(truth)) * 500_000_000,
                     T_world_cam_gt=None)
    seen = []

    def spy(plan, lmap, scores, ids, sequence, keep):
        seen.append(sequence.jump)
        return result_columns(plan, lmap, scores, ids, sequence, keep=keep)

    seq = SequenceParams(window=20, jump=8.0, search_k=20, mode="smooth")
    columns_with_prior(plan, lmap, g_s, g_i, gated, prior, PriorParams(sequence_jump=3.0), seq, 10, spy)
    assert seen and set(seen) == {3.0}
    seen.clear()
    columns_with_prior(plan, lmap, g_s, g_i, None, None, PriorParams(sequence_jump=3.0), seq, 10, spy)
    assert seen == [8.0]  # no prior: the run's own jump cost
