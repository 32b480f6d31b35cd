"""Links between map chains where mapped drives meet: the smoother passes from one drive's chain to another's.

The smoother (``sequence.py``) lays each (mapped drive, view) out as a chain; moving along a chain is cheap
and anything else is a ``jump``. A map built from a fleet holds many drives over the same streets, each
covering part of them, in either direction: a car driving through such a map keeps passing from one
drive's chain to another's (the street it is on was mapped by drive A here and by drive B after the next
crossing), and the reversed views of one drive lie a lane beside the real views of a drive that went the
other way. Charging each of those passes as a jump would make the path wait for several queries' worth of
evidence before following the car onto the other chain.

A link joins two map rows (views) that are within ``radius_m`` of each other and look within
``max_angle_deg`` of the same way, unless they are neighbours along one chain anyway. Crossing one costs
``link_cost`` (a fraction of one query's evidence). The angle limit keeps a link from turning the car on
the spot: a view of the same place looking the other way, or across a junction, stays a jump.

Each row keeps its three nearest links: on a map of two drives, the other drive's keyframe beside it and
that one's neighbours (the nearest alone lost most of the gain); on a fleet map of many drives over one
street, the nearest drives' (a path hops on from there), so the links stay a few per row and the
smoother's cost a small multiple of a one-drive map's (``modalink bench localize``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class ChainLinks:
    """The links into each linked slot of the laid-out map: ``sources[k, r]`` is the k-th slot that reaches
    ``targets[r]`` (-1: none), at most a few per slot, so one pass is a few contiguous gathers."""

    targets: np.ndarray  # (R,) slots that have links
    sources: np.ndarray  # (K, R) the slots linked to each, -1 = none

    def __len__(self) -> int:
        return int(np.count_nonzero(self.sources >= 0))

    def apply(self, a: np.ndarray, out: np.ndarray, cost: float) -> np.ndarray:
        """``out[m] = max(out[m], max over links n -> m of a[n] - cost)``, in place; returns ``out``."""
        if len(self.targets) == 0:
            return out
        padded = np.append(a, -np.inf)  # index -1 (no link) reads -inf
        best = padded[self.sources[0]]
        for k in range(1, len(self.sources)):
            np.maximum(best, padded[self.sources[k]], out=best)
        best -= cost
        np.maximum(best, out[self.targets], out=best)
        out[self.targets] = best
        return out


def no_links() -> ChainLinks:
    """A map without links (one drive, nothing near enough, or links switched off)."""
    return ChainLinks(targets=np.zeros(0, np.int64), sources=np.zeros((1, 0), np.int64))


def chain_links(slot_of: np.ndarray, chain_of: np.ndarray, positions_m: np.ndarray, view_axes: np.ndarray,
                radius_m: float, max_angle_deg: float, min_slot_gap: int, per_row: int = 3,
                candidates: int = 32) -> ChainLinks:
    """Links between map rows within ``radius_m`` and ``max_angle_deg`` of each other (see the module doc).

    Args:
        slot_of: (N,) each row's slot in the laid-out chains.
        chain_of: (N,) each row's chain number (one per mapped drive and view).
        positions_m: (N, 3) view camera centres.
        view_axes: (N, 3) unit optical axes of the views in the world.
        min_slot_gap: rows of one chain fewer than this many slots apart are chain neighbours, not links.
        per_row: each row keeps its nearest this many links in.
        candidates: how many nearest rows of each row are tested for a link.
    """
    n = len(slot_of)
    if n < 2 or not radius_m > 0:
        return no_links()
    # each row's nearest candidates (a bounded k, not all pairs: a street mapped by hundreds of drives
    # would give every row hundreds of neighbours); the angle and chain tests then leave the links
    k = min(n, candidates)
    dist, nb = cKDTree(np.asarray(positions_m, np.float64)).query(positions_m, k=k, distance_upper_bound=float(radius_m))
    dst = np.repeat(np.arange(n), k)
    src, dist = nb.reshape(-1), dist.reshape(-1)
    ok = (src < n) & (src != dst)  # missing neighbours come back as index n
    src, dst, dist = src[ok], dst[ok], dist[ok]
    axes = np.asarray(view_axes, np.float64)
    keep = np.einsum("ij,ij->i", axes[src], axes[dst]) >= math.cos(math.radians(max_angle_deg))
    keep &= (chain_of[src] != chain_of[dst]) | (np.abs(slot_of[src] - slot_of[dst]) >= min_slot_gap)
    src, dst, dist = src[keep], dst[keep], dist[keep]
    if len(src) == 0:
        return no_links()
    # the nearest few links into each row (the smoother's cost grows with their number)
    order = np.lexsort((dist, dst))
    src, dst = src[order], dst[order]
    group = np.concatenate([[True], dst[1:] != dst[:-1]])
    start = np.maximum.accumulate(np.where(group, np.arange(len(dst)), 0))
    rank = np.arange(len(dst)) - start
    keep = rank < per_row
    src, dst, rank = src[keep], dst[keep], rank[keep]
    targets, row = np.unique(slot_of[dst], return_inverse=True)
    sources = np.full((int(rank.max()) + 1, len(targets)), -1, np.int64)
    sources[rank, row] = slot_of[src]
    return ChainLinks(targets=targets.astype(np.int64), sources=sources)


def with_links(chains, positions_m: np.ndarray, quat_xyzw: np.ndarray, radius_keyframes: float, max_angle_deg: float):
    """``chains`` (a ``sequence.MapChains``) with its links: rows within ``radius_keyframes`` spacings and
    ``max_angle_deg``; ``quat_xyzw`` (N, 4) the views' camera rotations in the world (optical axis = z)."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    if not radius_keyframes > 0 or len(positions_m) < 2 or chains.chain_of is None:
        return replace(chains, links=no_links())
    axes = Rotation.from_quat(np.asarray(quat_xyzw, np.float64)).as_matrix()[:, :, 2]
    radius_m = float(radius_keyframes) * chains.spacing_m
    gap = int(math.ceil(radius_keyframes)) + 1  # nearer along one chain: the motion band reaches it anyway
    return replace(chains, links=chain_links(chains.slot_of, chains.chain_of, np.asarray(positions_m, np.float64), axes,
                                             radius_m, max_angle_deg, gap))
