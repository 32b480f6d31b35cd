"""Sequence filtering of per-image matches: max-product filtering (online) or smoothing (whole drive)
over the map's keyframe chains.

A single camera image is often ambiguous (streets look alike); a drive is a sequence, and consecutive
camera frames must match map keyframes that are close along a mapped drive. This is the idea of SeqSLAM
(Milford & Wyeth 2012) and of the HMM localisers in the place-recognition literature, here as an online
(causal) filter, so a car can run it frame by frame:

    a_t(m) = e_t(m) + max( gamma * max_{|j| <= J_t} (a_{t-1}(m + j) - c |j|),   gamma * max_m' a_{t-1}(m') - jump )

- States m are the map rows (one per keyframe and view), laid out as one chain per (mapped drive, view)
  in keyframe-index order; moving j steps along a chain is free, jumping anywhere else (another drive,
  another view of the same keyframe, the car left the mapped route, or the filter was wrong) costs
  ``jump``. A car drives the way its camera looks: along a 0 deg view's chain that is towards higher
  keyframe indices (the mapped drive's own direction), along a 180 deg view's chain towards lower ones (a
  car driving against the mapped direction). Moving the other way along a chain, which only a car in
  reverse gear does, costs ``reverse_cost`` per keyframe more; views across the street (90, 270 deg)
  are free both ways. So the reversed drive follows the 180 deg chain at decreasing indices exactly as
  naturally as the mapped direction follows the 0 deg chain, and a path that slides backwards along the
  wrong view's chain (the two views of one stretch often look alike) pays for it.
- ``J_t`` is how many keyframes the car can pass between two queries: ``max_speed_mps * dt / spacing``,
  from the query stamps and the map's median keyframe spacing, so no odometry is needed.
- ``e_t(m)`` is the evidence of query t for keyframe m from its top-k list only, scaled per query to
  [0, 1]: ``(s - s_k) / (s_1 - s_k)`` for the listed keyframes, 0 for the others. Only top-k lists are
  used, so the filter works with any index (flat or compact) and any map size (O(N) per query).
  On a map of several views per keyframe each view also gets its own share (``view_share``, the weight
  w): a view's top ``k / n_views`` entries of the list, scaled to [0, 1] among themselves, and the
  evidence is ``(1 - w) * pooled + w * own share``. Why: rendered views score lower against camera
  images than the real view does (on the demo map the best 180 deg view of a query scores 0.37 on
  average, the best 0 deg view 0.40-0.45, whichever way the car drives), so in the pooled list a car
  driving against the mapped direction finds its own view's rows outranked by real views of other
  places, and the smoother gets little evidence where it is. The share alone (w = 1) gives the view a
  car is *not* seeing full evidence on every frame too; half of each had the best mean over the
  random walks of three simulated towns (see the config's comment).
- ``c`` (``step_cost``) makes a path that moves fewer keyframes per query a little better than one that
  zig-zags inside the band: cars move smoothly.
- ``gamma`` (< 1) forgets old evidence: the filter effectively looks back about ``1 / (1 - gamma)`` frames
  (``window``).

``mode="smooth"`` (the default for ``localize``, which reads a whole recorded drive) runs the same recursion
backwards in time too, and ranks keyframes by ``forward_t + backward_t - e_t``: the best path through
query t given the whole drive, not only its past (a max-product forward-backward pass). It removes the
filter's lag after ambiguous stretches and after the car re-enters the mapped area (on the demo, with the
same per-image matches, recall@1 0.76 causal -> 0.87 smoothed). The forward arrays are kept only at
every ~sqrt(Q)-th query and recomputed block by block on the way back, so memory is O(sqrt(Q) * N).

With ``speed_cost`` > 0 the smoother runs twice: the first pass's best path gives the car's local speed
(keyframes per second over +-``speed_window`` queries, jumps left out: ``path_speed``), and the second
pass charges ``speed_cost * | |j| - v dt |`` for moving j keyframes where the car's speed v predicts
``v dt``. Why: where neighbouring keyframes look alike, the first pass's path slides two keyframes ahead
or behind (10-15 m, just past the recall threshold) at no cost; a car does not change speed that way.
The speed comes from the path itself, not from odometry, so stops and speed changes are followed over
the window. On the demo (four models, the same drive-1 queries) mean recall@1 rose 0.888 -> 0.931.

With ``substeps`` R > 1 (``map_chains``) each keyframe spacing holds R states, so the path moves in
steps of 1/R keyframe. Why: with whole keyframes the speed prior charges ``| |j| - v dt |`` per query,
and for a car passing 0.8 spacings per query the cheapest path steps 1 keyframe every query and runs a
keyframe ahead every five queries until evidence pulls it back (on the demo's reversed drive 27 of
364 queries 10-30 m off). The costs are per keyframe at any R (divided by R per slot), an in-between
state is the place of its nearer keyframe and takes that keyframe's evidence, and the output lists
each keyframe once (its best state). Too many states per keyframe let a wrong path creep along a chain
at a fraction of a keyframe per query and take each keyframe's evidence R times (R = 5 lost the
reversed drive on two demo models; 3 is the default).

The filter's own ranking (top-k of ``a_t``) replaces the per-image ranking; ``localize`` keeps the
per-image best match in ``image_*`` columns so both can be evaluated.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.ndimage import maximum_filter1d

from schemas.config import LocalizeConfig
from stages.localize.links import ChainLinks

NEG = -1e9
_CONFIG = LocalizeConfig()


@dataclass(frozen=True)
class SequenceParams:
    """Filter settings: look-back window (frames), jump cost, speed bound for the motion band.

    Each field but ``max_band`` is ``localize.sequence_<field>`` of the config and takes its default from
    there (one set of defaults); :func:`stages.localize.window.sequence_params` builds one from a config.
    """

    window: int = _CONFIG.sequence_window  # -1: derived per drive from its query rate and the map's spacing (stages/localize/window.py)
    jump: float = _CONFIG.sequence_jump
    max_speed_mps: float = _CONFIG.sequence_max_speed_mps
    max_band: int = 25  # at most this many keyframes passed between two queries (slow rates, big gaps)
    search_k: int = _CONFIG.sequence_search_k  # per-image matches the filter takes as evidence (more than the stored top-k)
    step_cost: float = _CONFIG.sequence_step_cost  # cost per keyframe moved between two queries (prefers smooth paths)
    speed_cost: float = _CONFIG.sequence_speed_cost  # smooth mode: cost per keyframe of deviation from the path's own local speed
    speed_window: int = _CONFIG.sequence_speed_window  # queries on each side over which that local speed is measured
    mode: Literal["causal", "smooth"] = _CONFIG.sequence_mode  # "causal": each query from its past only (online); "smooth": from the whole drive
    window_keyframes: float = _CONFIG.sequence_window_keyframes  # derived window: this many map keyframe spacings of travel...
    typical_speed_mps: float = _CONFIG.sequence_typical_speed_mps  # ... at this speed
    max_view_empty: float = _CONFIG.sequence_max_view_empty  # map views at least this empty on average give no evidence (localize)
    link_radius_keyframes: float = _CONFIG.sequence_link_radius_keyframes  # links between chains (links.py): this many spacings apart at most, 0 = none
    link_max_angle_deg: float = _CONFIG.sequence_link_max_angle_deg  # ... looking within this angle of each other
    link_cost: float = _CONFIG.sequence_link_cost  # ... crossing one costs this (one query's evidence is at most 1)
    reverse_cost: float = _CONFIG.sequence_reverse_cost  # per keyframe moved against the way a chain's view looks
    view_share: float = _CONFIG.sequence_view_share  # weight of each view's own share of a query's list (0: the pooled list only)
    substeps: int = _CONFIG.sequence_substeps  # states per keyframe spacing along a chain (map_chains)


@dataclass
class MapChains:
    """Map keyframes laid out along their drives: a 1-D array with -inf gaps between drives."""

    slot_of: np.ndarray  # (N,) position of keyframe id m in the laid-out array
    id_at: np.ndarray  # (L,) keyframe id at each slot, -1 in the gaps
    spacing_m: float  # median distance between consecutive keyframes of a drive
    # (first slot, last slot) of each chain whose drive ends where it started (a loop): its ends are neighbours
    loops: tuple[tuple[int, int], ...] = ()
    chain_of: np.ndarray | None = None  # (N,) chain number of each keyframe id (one chain per drive and view)
    links: ChainLinks | None = None  # where chains of other drives (or another stretch of one) meet: links.py
    # (L,) per slot, the way a car seeing that view drives along the chain: +1 to higher keyframe indices
    # (view looks within 45 deg of the mapped drive's heading), -1 to lower ones (within 45 deg of behind),
    # 0 for views across the street and in the gaps. None: every chain +1 (1.x layouts built by hand).
    forward_step: np.ndarray | None = None
    # (N,) per keyframe id, which of the map's view headings it is (0 .. n_views - 1, in yaw order); None:
    # one view per keyframe
    view_class: np.ndarray | None = None
    # slots per keyframe spacing: keyframe i of a chain sits at its chain's first slot + i * substeps, and
    # the slots between two keyframes are positions between them (``id_at``: the nearer keyframe's id)
    substeps: int = 1

    @property
    def n_views(self) -> int:
        """How many view headings the map has (1 without ``view_class``)."""
        return 1 if self.view_class is None or len(self.view_class) == 0 else int(self.view_class.max()) + 1


def map_chains(drive: np.ndarray, keyframe_index: np.ndarray, positions: np.ndarray, gap: int,
               view_yaw_deg: np.ndarray | None = None, substeps: int = 1) -> MapChains:
    """Lay map rows out as chains, one per (drive, view), each in keyframe-index order, ``gap`` keyframe
    spacings of empty slots apart.

    A view's chain is the mapped drive seen at that heading: a car driving the street against the mapped
    direction matches the 180 deg view at decreasing keyframe indices, which ``forward_step`` (-1 on that
    chain) makes as natural as moving forward along the 0 deg chain. ``view_yaw_deg`` None: one view per
    keyframe (1.x maps).

    ``substeps`` R > 1 puts R slots on each keyframe spacing: a path can then stand between two keyframes,
    so a car that passes, say, 0.8 spacings per query is followed at its own pace. With whole keyframes
    the path moves 1 per query where the speed prior's cheapest step is 1, and runs a spacing ahead every
    few queries (past the 10 m recall radius after a dozen). Each in-between slot is the place of its
    nearer keyframe (``id_at``) and takes that keyframe's evidence.
    """
    R = int(substeps)
    if R < 1:
        raise ValueError(f"substeps {substeps}: give an integer >= 1")
    drive = np.asarray(drive).astype(str)
    views = np.zeros(len(drive), np.float64) if view_yaw_deg is None else np.asarray(view_yaw_deg, np.float64)
    _, drive_rank = np.unique(drive, return_inverse=True)
    order = np.lexsort((np.asarray(keyframe_index), views, drive_rank.ravel()))
    keys = np.stack([drive_rank.ravel()[order], views[order]], axis=1)
    # chain number of each row in order: a new chain starts where (drive, view) changes
    starts = np.concatenate([[False], (keys[1:] != keys[:-1]).any(axis=1)]) if len(order) else np.zeros(0, bool)
    rank = np.cumsum(starts)
    slot_of = np.empty(len(order), np.int64)
    slot_of[order] = R * (np.arange(len(order)) + gap * rank)  # vectorised: maps of 1M keyframes too
    # R slots per keyframe; the R - 1 after a chain's last keyframe are empty like the gap
    id_at = np.full(R * (len(order) + gap * (int(rank[-1]) if len(rank) else 0)), -1, np.int64)
    id_at[slot_of[order]] = order
    same = ~starts[1:]  # consecutive keyframes of one chain
    inner = slot_of[order[:-1]][same]  # slots of the keyframes that have a next one on their chain
    all_steps = np.linalg.norm(np.diff(np.asarray(positions)[order], axis=0), axis=1)[same]
    spacing = float(np.median(all_steps[all_steps > 0])) if (all_steps > 0).any() else 5.0
    chain_of = np.empty(len(order), np.int64)
    chain_of[order] = rank
    forward_step = np.zeros(len(id_at), np.int8)
    forward_step[slot_of] = view_forward_step(views)
    for r in range(1, R):  # in-between slots: the nearer keyframe's place (the left one at the midpoint),
        id_at[inner + r] = order[:-1][same] if 2 * r <= R else order[1:][same]
        forward_step[inner + r] = forward_step[inner]  # and its chain's way (one chain, one view)
    _, view_class = np.unique(np.round(views % 360.0, 6), return_inverse=True)
    return MapChains(slot_of=slot_of, id_at=id_at, spacing_m=spacing,
                     loops=_loops(np.asarray(positions)[order], slot_of[order], starts, spacing), chain_of=chain_of,
                     forward_step=forward_step, view_class=view_class.ravel().astype(np.int64), substeps=R)


def view_forward_step(view_yaw_deg: np.ndarray) -> np.ndarray:
    """(N,) int8: +1 where a view looks within 45 deg of the mapped drive's heading, -1 within 45 deg of
    behind it, 0 across (the way along the chain a car that sees this view drives; see ``MapChains``)."""
    c = np.cos(np.radians(np.asarray(view_yaw_deg, np.float64)))
    half = np.cos(np.radians(45.0)) - 1e-9
    return np.where(c > half, 1, np.where(c < -half, -1, 0)).astype(np.int8)


def _loops(pos_sorted: np.ndarray, slots_sorted: np.ndarray, starts: np.ndarray, spacing_m: float,
           min_keyframes: int = 8) -> tuple[tuple[int, int], ...]:
    """(first, last) slots of the chains that close on themselves: last keyframe within 1.5 spacings of the first.

    A mapping drive that starts and ends at the depot is one loop; without the link a car crossing the
    drive's start would have to jump between the chain's two ends, which the filter charges as leaving
    the map. Short chains (under ``min_keyframes``) are never loops: their ends are near by construction.
    """
    if len(slots_sorted) == 0:
        return ()
    first = np.flatnonzero(np.concatenate([[True], starts[1:]]))
    last = np.concatenate([first[1:] - 1, [len(slots_sorted) - 1]])
    out = []
    for a, b in zip(first, last):
        if b - a + 1 >= min_keyframes and np.linalg.norm(pos_sorted[b] - pos_sorted[a]) <= 1.5 * spacing_m:
            out.append((int(slots_sorted[a]), int(slots_sorted[b])))
    return tuple(out)


def _unit(s: np.ndarray) -> np.ndarray:
    """``(s - min) / (max - min)``; all ones when the scores are equal."""
    lo, hi = s.min(), s.max()
    return (s - lo) / (hi - lo) if hi > lo else np.ones_like(s)


def listed_evidence(topk_ids: np.ndarray, topk_scores: np.ndarray, view_class: np.ndarray | None = None,
                    n_views: int = 1, view_share: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(ids, evidence) of the keyframes in one query's top-k list: ``(s - s_k) / (s_1 - s_k)`` (ids -1 dropped).

    With ``view_class`` ((N,) view heading of each map row, 0 .. ``n_views`` - 1), ``n_views`` > 1 and
    ``view_share`` w > 0, each view also takes its own best ``K // n_views`` entries of the list (K its
    length), scaled to [0, 1] among themselves, and an entry's evidence is ``(1 - w) * pooled + w * own``
    (0 own past its view's share): a view that scores lower across the board still gets evidence where
    it fits best.
    """
    ok = topk_ids >= 0
    ids, s = topk_ids[ok], topk_scores[ok].astype(np.float64)
    if len(s) == 0:
        return ids, s
    pooled = _unit(s)
    if view_class is None or n_views <= 1 or view_share <= 0:
        return ids, pooled
    cap = max(1, len(topk_ids) // n_views)
    cls = view_class[ids]
    own = np.zeros_like(s)
    rank = np.argsort(-s, kind="stable")  # best first (search lists are; a fused list may not be)
    for c in np.unique(cls):
        take = rank[cls[rank] == c][:cap]
        own[take] = _unit(s[take])
    w = min(float(view_share), 1.0)
    return ids, (1.0 - w) * pooled + w * own


def evidence(topk_ids: np.ndarray, topk_scores: np.ndarray, n_map: int, view_class: np.ndarray | None = None,
             n_views: int = 1, view_share: float = 1.0) -> np.ndarray:
    """(N,) evidence of one query for every keyframe from its top-k list (``listed_evidence``; 0 unlisted)."""
    e = np.zeros(n_map, np.float64)
    ids, value = listed_evidence(topk_ids, topk_scores, view_class, n_views, view_share)
    e[ids] = value
    return e


Reverse = tuple[np.ndarray, np.ndarray, float]  # (up (L,) bool, down (L,) bool, cost per keyframe)


def band_max(a: np.ndarray, band: int, step_cost: float, speed_cost: float = 0.0, expect: float = 0.0,
             reverse: Reverse | None = None) -> np.ndarray:
    """``max_{|j| <= band} a[m - j] - step_cost |j| - speed_cost | |j| - expect | - r_m(j) |j|`` for every slot m.

    ``expect`` is how many keyframes the car is expected to pass (either direction); slots beyond the
    ends count as NEG. ``reverse`` = (up, down, cost): ``r_m(j)`` is ``cost`` where ``up[m]`` and j > 0
    (arriving from a lower slot) or ``down[m]`` and j < 0 (from a higher one), else 0 (``reverse_costs``).
    """
    if band <= 0:
        return a
    if step_cost <= 0 and speed_cost <= 0 and reverse is None:
        return maximum_filter1d(a, size=2 * band + 1, mode="constant", cval=NEG)
    out = a - speed_cost * abs(expect)
    tmp = np.empty_like(a)
    for j in range(1, band + 1):
        cost = step_cost * j + speed_cost * abs(j - expect)
        if reverse is None:
            np.maximum(out[j:], a[:-j] - cost, out=out[j:])
            np.maximum(out[:-j], a[j:] - cost, out=out[:-j])
            continue
        up, down, rc = reverse
        n = len(a) - j
        t = tmp[:n]
        np.subtract(a[:-j], cost, out=t)  # from slot m - j: moving j keyframes up the chain
        np.subtract(t, rc * j, out=t, where=up[j:])
        np.maximum(out[j:], t, out=out[j:])
        np.subtract(a[j:], cost, out=t)  # from slot m + j: moving j keyframes down
        np.subtract(t, rc * j, out=t, where=down[:-j])
        np.maximum(out[:-j], t, out=out[:-j])
    return out


def reverse_costs(forward_step: np.ndarray | None, cost: float) -> Reverse | None:
    """``band_max``'s ``reverse``: moving up a chain whose car drives down it (forward_step -1), or down one
    whose car drives up it (+1), costs ``cost`` per keyframe; None when ``cost`` is 0."""
    if cost <= 0 or forward_step is None:
        return None
    return forward_step < 0, forward_step > 0, float(cost)


def band_max_loops(a: np.ndarray, out: np.ndarray, loops: tuple[tuple[int, int], ...], band: int, step_cost: float,
                   speed_cost: float = 0.0, expect: float = 0.0,
                   reverse: Reverse | None = None, substeps: int = 1) -> np.ndarray:
    """``out`` (``band_max`` of ``a``) also over the wrap of each closed chain: the last slots of a loop
    reach its first ones and back, at the same cost per keyframe as along the chain (``substeps`` slots
    from its last keyframe to its first, as between any two)."""
    if band <= 0 or not loops:
        return out
    pad = substeps - 1  # the in-between slots across the wrap: none stored, NEG (no state there)
    for s0, s1 in loops:
        w = min(band, s1 - s0 + 1)

        def wrap(x, fill):  # tail then head: contiguous across the wrap
            return np.concatenate([x[s1 - w + 1:s1 + 1], np.full(pad, fill, x.dtype), x[s0:s0 + w]])

        seg = wrap(a, NEG)
        m = band_max(seg, band, step_cost, speed_cost, expect,
                     None if reverse is None else (wrap(reverse[0], False), wrap(reverse[1], False), reverse[2]))
        np.maximum(out[s1 - w + 1:s1 + 1], m[:w], out=out[s1 - w + 1:s1 + 1])
        np.maximum(out[s0:s0 + w], m[w + pad:], out=out[s0:s0 + w])
    return out


def path_speed(slots: np.ndarray, stamps_ns: np.ndarray, half_window: int, max_step: int) -> np.ndarray:
    """(Q,) keyframes per second along a path (time order), each over its +-``half_window`` queries.

    Steps longer than ``max_step`` slots are jumps between chains or wrong stretches, not motion: they
    are left out. A query whose window has no step left takes the path's overall speed.
    """
    Q = len(slots)
    if Q < 2:
        return np.zeros(Q)
    d = np.abs(np.diff(slots)).astype(np.float64)
    dt = np.diff(np.asarray(stamps_ns, np.float64)) * 1e-9
    ok = (d <= max_step) & (dt > 0)
    d, dt = np.where(ok, d, 0.0), np.where(ok, dt, 0.0)
    overall = d.sum() / dt.sum() if dt.sum() > 0 else 0.0
    cd, ct = np.concatenate([[0.0], np.cumsum(d)]), np.concatenate([[0.0], np.cumsum(dt)])
    i = np.arange(Q)
    lo, hi = np.maximum(i - half_window, 0), np.minimum(i + half_window, Q - 1)  # steps lo..hi-1
    dist, time = cd[hi] - cd[lo], ct[hi] - ct[lo]
    return np.where(time > 0, dist / np.where(time > 0, time, 1.0), overall)


class _Recursion:
    """The filter's recursion over queries in a given order (shared by the forward and backward passes)."""

    def __init__(self, topk_ids, topk_scores, stamps_ns, chains: MapChains, params: SequenceParams):
        self.stamps = np.asarray(stamps_ns)
        self.chains, self.p = chains, params
        self.gamma = 1.0 - 1.0 / max(params.window, 1)
        self.valid = chains.id_at >= 0
        self.gaps = np.flatnonzero(~self.valid)  # few slots (between chains): set to NEG in place
        self.L = len(chains.id_at)
        self.speed: np.ndarray | None = None  # (Q,) slots/s: the speed prior's, once known
        # costs per keyframe spacing -> per slot (a path moving one keyframe pays the same at any substeps)
        self.R = R = chains.substeps
        self.step_cost, self.speed_cost = params.step_cost / R, params.speed_cost / R
        self.reverse = reverse_costs(chains.forward_step, params.reverse_cost / R)
        self._link_costs: dict[bool, np.ndarray] = {}
        # each query's (slots, evidence), once: every pass and block recomputation reads it again
        self._listed = []
        n_views = chains.n_views  # a max over every row: once, not per query
        for q in range(len(topk_ids)):
            ids, value = listed_evidence(topk_ids[q], topk_scores[q], chains.view_class, n_views, params.view_share)
            self._listed.append((chains.slot_of[ids], value))

    def link_costs(self, backward: bool) -> np.ndarray:
        """(K, R) each link's cost without the speed prior (fixed for the drive; one array per direction)."""
        if backward not in self._link_costs:
            p = self.p
            self._link_costs[backward] = self.chains.links.move_costs(p.link_cost, p.step_cost, p.reverse_cost, backward)
        return self._link_costs[backward]

    def band(self, dt_s: float) -> int:
        """How many slots the car can pass in ``dt_s`` seconds (the motion band)."""
        p = self.p
        return int(min(p.max_band * self.R, np.ceil(p.max_speed_mps * dt_s * self.R / max(self.chains.spacing_m, 1e-3))))

    def evidence(self, q: int) -> np.ndarray:
        """(L,) evidence of query q on the laid-out slots (in-between slots: their nearer keyframe's)."""
        e = np.zeros(self.L)
        slots, value = self._listed[q]
        e[slots] = value  # straight onto the slots: no (N,) array per query and pass
        for r in range(1, self.R // 2 + 1):  # out to the midpoints, which take the better of their two
            for side in (slots + r, slots - r):
                ok = (side >= 0) & (side < self.L)  # past a chain's end lies an empty slot (NEG in the step)
                np.maximum.at(e, side[ok], value[ok])
        return e

    def step(self, a: np.ndarray | None, q: int, prev: int | None, backward: bool = False) -> np.ndarray:
        """a_q from a_prev (None: the first query of the pass); q's evidence stays in ``last_evidence``.
        ``backward``: the pass runs back in time (prev is the later query)."""
        e = self.last_evidence = self.evidence(q)
        if a is None:
            return np.where(self.valid, e, NEG)
        p = self.p
        dt = abs(float(self.stamps[q] - self.stamps[prev])) * 1e-9
        band = self.band(dt)
        speed_prior = self.speed is not None and p.speed_cost > 0
        if speed_prior:
            expect = 0.5 * (self.speed[q] + self.speed[prev]) * dt
            costs = (self.step_cost, self.speed_cost, expect)
        else:
            costs = (self.step_cost,)
        # backwards in time the car's motion runs the other way along the chain: the two costs swap
        reverse = self.reverse
        if reverse is not None and backward:
            reverse = (reverse[1], reverse[0], reverse[2])
        stay = band_max(a, band, *costs, reverse=reverse)
        if stay is a:
            stay = a.copy()
        band_max_loops(a, stay, self.chains.loops, band, *costs, reverse=reverse, substeps=self.R)
        links = self.chains.links
        if links is not None and len(links.targets):
            # onto another drive's chain where the two meet, paying for the move the link makes
            cost = self.link_costs(backward)
            if speed_prior:
                speed = links.speed_costs(p.speed_cost, expect / self.R, backward)  # links count keyframes
                cost = np.add(speed, cost, out=speed)
            links.apply(a, stay, cost)
        # in place on the fresh array (no masked copies: a map of several views per keyframe has many slots)
        np.maximum(stay, a.max() - p.jump / self.gamma, out=stay)
        stay *= self.gamma
        stay += e
        stay[self.gaps] = NEG
        stay -= stay.max()  # keep the numbers bounded; the ranking is unchanged (gaps hold NEG: max is a valid slot's)
        stay[self.gaps] = NEG
        return stay

    def run(self, order, a=None, prev=None):
        """Yield (q, a_q) along ``order``, starting from state ``a`` after query ``prev``."""
        for q in order:
            a = self.step(a, int(q), prev)
            prev = int(q)
            yield prev, a


def _top(score: np.ndarray, valid: np.ndarray, id_at: np.ndarray, k: int,
         chains: MapChains | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The k best keyframe ids by ``score`` (L,) over the slots; with substeps, each keyframe by the best of
    its own slot and the in-between slots nearer to it (``chains``), so no id is listed twice."""
    if chains is not None and chains.substeps > 1:
        half = chains.substeps // 2
        per_id = maximum_filter1d(score, size=2 * half + 1, mode="constant", cval=NEG)[chains.slot_of]
        top = _best_first(per_id, k)  # one entry per keyframe id, all of them states
        return top.astype(np.int64), per_id[top]
    top = _best_first(score, k)
    top = top[valid[top]][:k]
    return id_at[top], score[top]


def _best_first(score: np.ndarray, k: int) -> np.ndarray:
    """Indices of the k highest ``score`` entries, best first (ties in index order)."""
    n = len(score)
    top = np.argpartition(-score, min(k, n - 1))[:k] if n > k else np.arange(n)
    return top[np.argsort(-score[top], kind="stable")]


def filter_matches(topk_ids: np.ndarray, topk_scores: np.ndarray, stamps_ns: np.ndarray, chains: MapChains,
                   params: SequenceParams, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run the filter (or smoother, ``params.mode``) over one drive's queries -> (Q, k) keyframe ids and scores.

    Args:
        topk_ids, topk_scores: (Q, K) per-image search results (ids -1 = no result).
        stamps_ns: (Q,) query stamps (sets the motion band per step); queries are taken in time order.
        chains: the map's layout from ``map_chains``.
        k: how many ranked ids to return per query (default K).
    """
    Q, K = topk_ids.shape
    k = K if k is None else k
    if params.window < 1:
        raise ValueError(f"sequence window {params.window}: derive it first (stages.localize.window) or give >= 1 frame")
    rec = _Recursion(topk_ids, topk_scores, stamps_ns, chains, params)
    out_ids = np.full((Q, k), -1, np.int64)
    out_scores = np.zeros((Q, k), np.float32)

    def emit(q: int, score: np.ndarray) -> None:
        ids, sc = _top(score, rec.valid, chains.id_at, k, chains)
        out_ids[q, : len(ids)] = ids
        out_scores[q, : len(ids)] = sc

    order = np.argsort(np.asarray(stamps_ns), kind="stable")
    if params.mode == "causal":
        for q, a in rec.run(order):
            emit(q, a)
        return out_ids, out_scores
    if params.speed_cost <= 0 or Q < 2:
        _smooth(rec, order, Q, emit)
        return out_ids, out_scores
    best = _smooth(rec, order, Q, lambda q, score: None)
    # second pass: the same smoother, with the car's local speed along the first pass's path as a prior
    stamps = rec.stamps[order]
    max_step = max(rec.band(float(np.median(np.diff(stamps))) * 1e-9), 1)  # longer steps are jumps
    rec.speed = np.empty(Q)
    rec.speed[order] = path_speed(chains.slot_of[best[order]], stamps, params.speed_window, max_step)
    _smooth(rec, order, Q, emit)
    return out_ids, out_scores


def _smooth(rec: _Recursion, order: np.ndarray, Q: int, emit) -> np.ndarray:
    """One forward-backward pass; calls ``emit(q, max-marginal)`` per query, returns each query's best id.

    Forward states are kept at block starts (every ~sqrt(Q) queries) and recomputed per block while the
    backward pass walks back, so memory is O(sqrt(Q) L).
    """
    block = max(1, int(np.ceil(np.sqrt(Q))))
    starts: dict[int, tuple[np.ndarray, int]] = {}  # position in order -> (a before it, its predecessor)
    a, prev = None, None
    for pos, (q, a_next) in enumerate(rec.run(order)):
        if pos % block == 0:
            starts[pos] = (a, prev)
        a, prev = a_next, q
    best = np.full(Q, -1, np.int64)
    b, b_prev = None, None
    for s in sorted(starts, reverse=True):
        a0, p0 = starts[s]
        fwd = [a_q for _q, a_q in rec.run(order[s:s + block], a0, p0)]
        for pos in range(min(s + block, Q) - 1, s - 1, -1):
            q = int(order[pos])
            b = rec.step(b, q, b_prev, backward=True)
            b_prev = q
            score = fwd[pos - s] + b
            score -= rec.last_evidence
            score[rec.gaps] = NEG
            best[q] = rec.chains.id_at[int(np.argmax(score))]
            emit(q, score)
    return best
