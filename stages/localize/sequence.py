"""Sequence filtering of per-image matches: a causal max-product filter over the map's keyframe chains.

A single camera image is often ambiguous (streets look alike); a drive is a sequence, and consecutive
camera frames must match map keyframes that are close along a mapped drive. This is the idea of SeqSLAM
(Milford & Wyeth 2012) and of the HMM localisers in the place-recognition literature, here as an online
(causal) filter, so a car can run it frame by frame:

    a_t(m) = e_t(m) + max( gamma * max_{|j| <= J_t} a_{t-1}(m + j),   gamma * max_m' a_{t-1}(m') - jump )

- States m are the map keyframes, ordered along each mapped drive (keyframe index); moving j steps along
  the same drive is free, jumping anywhere else (the car left the mapped route, or the filter was wrong)
  costs ``jump``. Both directions are allowed, so a drive that traverses the map backwards also works.
- ``J_t`` is how many keyframes the car can pass between two queries: ``max_speed_mps * dt / spacing``,
  from the query stamps and the map's median keyframe spacing, so no odometry is needed.
- ``e_t(m)`` is the evidence of query t for keyframe m from its top-k list only, scaled per query to
  [0, 1]: ``(s - s_k) / (s_1 - s_k)`` for the listed keyframes, 0 for the others. Only top-k lists are
  used, so the filter works with any index (flat or compact) and any map size (O(N) per query).
- ``gamma`` (< 1) forgets old evidence: the filter effectively looks back about ``1 / (1 - gamma)`` frames
  (``window``).

The filter's own ranking (top-k of ``a_t``) replaces the per-image ranking; ``localize`` keeps the
per-image best match in ``image_*`` columns so both can be evaluated.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import maximum_filter1d

NEG = -1e9


@dataclass(frozen=True)
class SequenceParams:
    """Filter settings: look-back window (frames), jump cost, speed bound for the motion band."""

    window: int = 20
    jump: float = 4.0
    max_speed_mps: float = 20.0
    max_band: int = 25  # at most this many keyframes passed between two queries (slow rates, big gaps)
    search_k: int = 50  # per-image matches the filter takes as evidence (more than the stored top-k)


@dataclass
class MapChains:
    """Map keyframes laid out along their drives: a 1-D array with -inf gaps between drives."""

    slot_of: np.ndarray  # (N,) position of keyframe id m in the laid-out array
    id_at: np.ndarray  # (L,) keyframe id at each slot, -1 in the gaps
    spacing_m: float  # median distance between consecutive keyframes of a drive


def map_chains(drive: np.ndarray, keyframe_index: np.ndarray, positions: np.ndarray, gap: int) -> MapChains:
    """Order map keyframes by (drive, keyframe index) and leave ``gap`` empty slots between drives."""
    drive = np.asarray(drive).astype(str)
    order = np.lexsort((np.asarray(keyframe_index), drive))
    _, rank = np.unique(drive[order], return_inverse=True)  # drive number of each keyframe, in order
    rank = rank.ravel()
    slot_of = np.empty(len(order), np.int64)
    slot_of[order] = np.arange(len(order)) + gap * rank  # vectorised: maps of 1M keyframes too
    id_at = np.full(len(order) + gap * (int(rank[-1]) if len(rank) else 0), -1, np.int64)
    id_at[slot_of[order]] = order
    same = rank[1:] == rank[:-1]  # consecutive keyframes of one drive
    all_steps = np.linalg.norm(np.diff(np.asarray(positions)[order], axis=0), axis=1)[same]
    spacing = float(np.median(all_steps[all_steps > 0])) if (all_steps > 0).any() else 5.0
    return MapChains(slot_of=slot_of, id_at=id_at, spacing_m=spacing)


def evidence(topk_ids: np.ndarray, topk_scores: np.ndarray, n_map: int) -> np.ndarray:
    """(N,) evidence of one query for every keyframe from its top-k list (listed: (s - s_k)/(s_1 - s_k))."""
    e = np.zeros(n_map, np.float64)
    ok = topk_ids >= 0
    ids, s = topk_ids[ok], topk_scores[ok].astype(np.float64)
    if len(s) == 0:
        return e
    lo, hi = s.min(), s.max()
    e[ids] = (s - lo) / (hi - lo) if hi > lo else 1.0
    return e


def filter_matches(topk_ids: np.ndarray, topk_scores: np.ndarray, stamps_ns: np.ndarray, chains: MapChains,
                   params: SequenceParams = SequenceParams(), k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run the filter over one drive's queries (time order) -> (Q, k) keyframe ids and filter scores.

    Args:
        topk_ids, topk_scores: (Q, K) per-image search results (ids -1 = no result).
        stamps_ns: (Q,) query stamps (sets the motion band per step).
        chains: the map's layout from ``map_chains``.
        k: how many ranked ids to return per query (default K).
    """
    Q, K = topk_ids.shape
    k = K if k is None else k
    n_map = len(chains.slot_of)
    gamma = 1.0 - 1.0 / max(params.window, 1)
    L = len(chains.id_at)
    valid = chains.id_at >= 0
    a = np.full(L, NEG)
    out_ids = np.zeros((Q, k), np.int64)
    out_scores = np.zeros((Q, k), np.float32)
    order = np.argsort(np.asarray(stamps_ns), kind="stable")
    prev_t = None
    for q in order:
        e_slots = np.zeros(L)
        e_slots[chains.slot_of] = evidence(topk_ids[q], topk_scores[q], n_map)
        if prev_t is None:
            a = np.where(valid, e_slots, NEG)
        else:
            dt = max(float(stamps_ns[q] - prev_t) * 1e-9, 0.0)
            band = int(min(params.max_band, np.ceil(params.max_speed_mps * dt / max(chains.spacing_m, 1e-3))))
            stay = maximum_filter1d(a, size=2 * band + 1, mode="constant", cval=NEG) if band > 0 else a
            best = a.max()
            a = np.where(valid, e_slots + gamma * np.maximum(stay, best - params.jump / gamma), NEG)
            a -= a[valid].max()  # keep the numbers bounded; the ranking is unchanged
        prev_t = stamps_ns[q]
        top = np.argpartition(-a, min(k, L - 1))[:k] if L > k else np.arange(L)
        top = top[np.argsort(-a[top], kind="stable")]
        top = top[valid[top]][:k]
        out_ids[q, : len(top)] = chains.id_at[top]
        out_ids[q, len(top):] = -1
        out_scores[q, : len(top)] = a[top]
    return out_ids, out_scores
