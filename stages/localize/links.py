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
``link_cost`` (a fraction of one query's evidence) plus what the same move costs along a chain: the link
knows how far it carries the car ahead along the way the car drives (``advance``, in keyframe spacings,
along the source view's optical axis), and pays the smoother's step, speed and reverse costs for that
distance. Without that, hopping between two drives of one street would be a cheap way to stand still or
to slide backwards, which the chain's own costs forbid. The angle limit keeps a link from turning the car
on the spot: a view of the same place looking the other way, or across a junction, stays a jump.

Each row keeps its three nearest links: on a map of two drives, the other drive's keyframe beside it and
that one's neighbours (the nearest alone lost most of the gain); on a fleet map of many drives over one
street, the nearest drives' (a path hops on from there), so the links stay a few per row and the
smoother's cost a small multiple of a one-drive map's (``modalink bench localize``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class ChainLinks:
    """The links into each linked slot of the laid-out map: ``sources[k, r]`` is the k-th slot that reaches
    ``targets[r]`` (-1: none), at most a few per slot, so one pass is a few contiguous gathers."""

    targets: np.ndarray  # (R,) slots that have links
    sources: np.ndarray  # (K, R) the slots linked to each, -1 = none
    # (K, R) keyframe spacings a car moves ahead (its driving direction) when it passes the link in time
    # order: source -> target along the source view's axis; and target -> source along the target's (the
    # backward pass reads links the other way in time). None: 0 (links of the same place).
    advance: np.ndarray | None = None
    advance_back: np.ndarray | None = None
    _abs_advance: dict = field(default_factory=dict, compare=False, repr=False)  # |advance| per direction, once

    def __len__(self) -> int:
        return int(np.count_nonzero(self.sources >= 0))

    def move_costs(self, link_cost: float, step_cost: float, reverse_cost: float, backward: bool = False) -> np.ndarray:
        """(K, R) cost of passing each link: ``link_cost`` + the chain's step cost for the distance it
        carries the car + ``reverse_cost`` per spacing it carries the car backwards (the speed prior's
        share comes per query, ``speed_costs``)."""
        d = self._advance(backward)
        return link_cost + step_cost * np.abs(d) + reverse_cost * np.maximum(-d, 0.0)

    def speed_costs(self, speed_cost: float, expect: float, backward: bool = False) -> np.ndarray:
        """(K, R) the speed prior's cost of each link's move when the car is expected to pass ``expect``
        keyframes (``sequence.band_max``: ``speed_cost * | |j| - expect |``)."""
        if backward not in self._abs_advance:  # the smoother asks once per query and pass
            self._abs_advance[backward] = np.abs(self._advance(backward))
        cost = np.abs(self._abs_advance[backward] - abs(expect))
        cost *= speed_cost
        return cost

    def _advance(self, backward: bool) -> np.ndarray:
        d = self.advance_back if backward else self.advance
        return np.zeros(self.sources.shape) if d is None else d

    def apply(self, a: np.ndarray, out: np.ndarray, cost) -> np.ndarray:
        """``out[m] = max(out[m], max over links n -> m of a[n] - cost)``, in place; returns ``out``.
        ``cost``: one number for every link, or (K, R) per link (``move_costs``)."""
        if len(self.targets) == 0:
            return out
        padded = np.append(a, -np.inf)  # index -1 (no link) reads -inf
        if np.ndim(cost) == 0:
            best = padded[self.sources[0]]
            for k in range(1, len(self.sources)):
                np.maximum(best, padded[self.sources[k]], out=best)
            best -= cost
        else:
            best = padded[self.sources[0]] - cost[0]
            for k in range(1, len(self.sources)):
                np.maximum(best, padded[self.sources[k]] - cost[k], out=best)
        np.maximum(best, out[self.targets], out=best)
        out[self.targets] = best
        return out


def no_links() -> ChainLinks:
    """A map without links (one drive, nothing near enough, or links switched off)."""
    return ChainLinks(targets=np.zeros(0, np.int64), sources=np.zeros((1, 0), np.int64))


def chain_links(slot_of: np.ndarray, chain_of: np.ndarray, positions_m: np.ndarray, view_axes: np.ndarray,
                radius_m: float, max_angle_deg: float, min_slot_gap: int, per_row: int = 3,
                candidates: int = 32, spacing_m: float = 0.0) -> ChainLinks:
    """Links between map rows within ``radius_m`` and ``max_angle_deg`` of each other (see the module doc).

    Args:
        slot_of: (N,) each row's slot in the laid-out chains.
        chain_of: (N,) each row's chain number (one per mapped drive and view).
        positions_m: (N, 3) view camera centres.
        view_axes: (N, 3) unit optical axes of the views in the world.
        min_slot_gap: rows of one chain fewer than this many slots apart are chain neighbours, not links.
        per_row: each row keeps its nearest this many links in.
        candidates: how many nearest rows of each row are tested for a link.
        spacing_m: the map's keyframe spacing, the unit of each link's ``advance`` (0: no advance kept).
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
    if not spacing_m > 0:
        return ChainLinks(targets=targets.astype(np.int64), sources=sources)
    pos = np.asarray(positions_m, np.float64)
    step = pos[dst] - pos[src]
    advance, advance_back = np.zeros(sources.shape), np.zeros(sources.shape)
    advance[rank, row] = np.einsum("ij,ij->i", step, axes[src]) / spacing_m
    advance_back[rank, row] = np.einsum("ij,ij->i", -step, axes[dst]) / spacing_m
    return ChainLinks(targets=targets.astype(np.int64), sources=sources, advance=advance, advance_back=advance_back)


def with_links(chains, positions_m: np.ndarray, quat_xyzw: np.ndarray, radius_keyframes: float, max_angle_deg: float):
    """``chains`` (a ``sequence.MapChains``) with its links: rows within ``radius_keyframes`` spacings and
    ``max_angle_deg``; ``quat_xyzw`` (N, 4) the views' camera rotations in the world (optical axis = z)."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    if not radius_keyframes > 0 or len(positions_m) < 2 or chains.chain_of is None:
        return replace(chains, links=no_links())
    axes = Rotation.from_quat(np.asarray(quat_xyzw, np.float64)).as_matrix()[:, :, 2]
    radius_m = float(radius_keyframes) * chains.spacing_m
    # nearer along one chain: the motion band reaches it anyway (in slots: substeps per keyframe)
    gap = (int(math.ceil(radius_keyframes)) + 1) * chains.substeps
    return replace(chains, links=chain_links(chains.slot_of, chains.chain_of, np.asarray(positions_m, np.float64), axes,
                                             radius_m, max_angle_deg, gap, spacing_m=chains.spacing_m))
