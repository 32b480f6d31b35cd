"""The sequence filter: chains along map drives, motion band from stamps, recovery from ambiguous images."""
from __future__ import annotations

import numpy as np
import pytest

from stages.localize.sequence import SequenceParams, band_max, evidence, filter_matches, map_chains, path_speed


def _params(**given) -> SequenceParams:
    """The filter as these cases were measured: causal, no step, speed or reverse cost, 50 matches as evidence."""
    return SequenceParams(**{"search_k": 50, "step_cost": 0.0, "speed_cost": 0.0, "speed_window": 10, "mode": "causal",
                             "reverse_cost": 0.0, **given})


def _map(n_per_drive: int = 40, spacing_m: float = 5.0):
    # two mapped drives along parallel streets 100 m apart, keyframe ids interleaved to test the ordering
    drive = np.array(["a", "b"] * n_per_drive)
    kf = np.repeat(np.arange(n_per_drive), 2)
    pos = np.zeros((2 * n_per_drive, 3))
    pos[:, 0] = kf * spacing_m
    pos[drive == "b", 1] = 100.0
    return drive, kf, pos


def test_chains_order_drives_and_spacing():
    drive, kf, pos = _map(5)
    ch = map_chains(drive, kf, pos, gap=3)
    assert ch.spacing_m == 5.0
    # drive a: ids 0,2,4,6,8 in slots 0..4; 3 empty slots; drive b: ids 1,3,.. in slots 8..12
    assert ch.id_at.tolist() == [0, 2, 4, 6, 8, -1, -1, -1, 1, 3, 5, 7, 9]
    assert ch.slot_of[[0, 8, 1, 9]].tolist() == [0, 4, 8, 12]


def test_substeps_put_states_between_keyframes():
    drive, kf, pos = _map(5)
    ch = map_chains(drive, kf, pos, gap=3, substeps=3)
    assert ch.substeps == 3 and ch.spacing_m == 5.0
    # drive a: keyframes (ids 0, 2, .., 8) every 3rd slot from 0, the 2 slots after its last empty; 3 spacings
    # of gap; drive b from slot 3 * (5 + 3) = 24
    assert ch.slot_of[[0, 2, 8, 1, 9]].tolist() == [0, 3, 12, 24, 36]
    assert len(ch.id_at) == 3 * (10 + 3)
    # each in-between slot is its nearer keyframe's place
    assert ch.id_at[:15].tolist() == [0, 0, 2, 2, 2, 4, 4, 4, 6, 6, 6, 8, 8, -1, -1]
    assert (ch.id_at[15:24] == -1).all() and ch.id_at[24:27].tolist() == [1, 1, 3]
    assert ch.forward_step[:15].tolist() == [1] * 13 + [0, 0]
    # 180 deg views: their chain (in-between slots too) runs the other way
    one = drive == "a"  # one drive of 5 keyframes, each with a 0 deg and a 180 deg view (ids 2k, 2k + 1)
    views = map_chains(np.repeat(drive[one], 2), np.repeat(kf[one], 2), np.repeat(pos[one], 2, axis=0), gap=3,
                       view_yaw_deg=np.tile([0.0, 180.0], 5), substeps=3)
    back = views.forward_step[views.slot_of[1]:views.slot_of[9] + 1]
    assert (back == -1).all() and len(back) == 13


def _paced_lists(seed: int, pace: float = 0.7, noise: float = 0.5):
    """One 600 m street of 5 m keyframes driven at ``pace`` spacings per query (2 Hz), each query's list the
    10 best of a score that falls off with distance (4 m scale) plus noise -> (keyframe positions, the
    car's x per query, ids, scores, stamps)."""
    n, spacing = 120, 5.0
    pos = np.zeros((n, 3))
    pos[:, 0] = np.arange(n) * spacing
    rng = np.random.default_rng(seed)
    q = int(110 / pace)
    x = 3.0 + pace * spacing * np.arange(q)
    score = np.exp(-((pos[None, :, 0] - x[:, None]) / 4.0) ** 2) + noise * rng.standard_normal((q, n))
    ids = np.argsort(-score, axis=1)[:, :10]
    scores = np.take_along_axis(score, ids, 1).astype(np.float32)
    return pos, x, ids, scores, (np.arange(q) * 0.5e9).astype(np.int64)


def _paced_drive(seed: int, substeps: int):
    """``_paced_lists`` smoothed -> the share of queries the smoother places within half a spacing, and the
    same for each image alone."""
    pos, x, ids, scores, stamps = _paced_lists(seed)
    chains = map_chains(np.array(["a"] * len(pos)), np.arange(len(pos)), pos, gap=26, substeps=substeps)
    out, _ = filter_matches(ids, scores, stamps, chains, SequenceParams(window=20, mode="smooth"))
    assert all(len(set(row)) == len(row) for row in out.tolist())  # each keyframe listed once
    near = lambda i: np.abs(pos[i, 0] - x) <= 5.0 / 2 + 1e-9  # noqa: E731
    return near(out[:, 0]).mean(), near(ids[:, 0]).mean()


def test_substeps_follow_a_car_between_keyframe_paces():
    # a car passing 0.7 spacings per query: whole-keyframe states step 1 where the speed prior is cheapest
    # and run ahead; 3 states per spacing follow it (measured over 30 seeds: +0.074 on average, never worse)
    gains = []
    for seed in range(8):
        whole, image = _paced_drive(seed, 1)
        thirds, _ = _paced_drive(seed, 3)
        assert whole > image + 0.3  # the smoother itself works at either
        gains.append(thirds - whole)
    assert min(gains) >= 0.0 and np.mean(gains) >= 0.03, gains


def test_evidence_scaled_per_query():
    e = evidence(np.array([3, 1, 2]), np.array([0.9, 0.7, 0.5]), 5)
    np.testing.assert_allclose(e, [0.0, 0.5, 0.0, 1.0, 0.0])


def test_each_view_takes_its_best_share_of_the_evidence():
    # rows 0-5: views 0, 1, 0, 1, 0, 1; a list of 4 on a two-view map: each view keeps its best 2, scaled alone
    view_class = np.array([0, 1, 0, 1, 0, 1])
    ids, scores = np.array([0, 2, 4, 1]), np.array([0.9, 0.8, 0.7, 0.4])
    e = evidence(ids, scores, 6, view_class, 2)
    # view 0: 0.9 -> 1, 0.8 -> 0, 0.7 dropped (past its share); view 1: its one row -> 1
    np.testing.assert_allclose(e, [1.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    e = evidence(np.array([1, 3, 0, 5, -1, -1]), np.array([0.9, 0.6, 0.5, 0.3, 0, 0]), 6, view_class, 2)
    # list of 6 (two unfilled): shares of 3; view 1: 0.9, 0.6, 0.3 -> 1, 0.5, 0; view 0: 0.5 alone -> 1
    np.testing.assert_allclose(e, [1.0, 1.0, 0.0, 0.5, 0.0, 0.0])
    # pooled (one view, or a share weight of 0): the whole list scaled together
    np.testing.assert_allclose(evidence(ids, scores, 6), [1.0, 0.0, 0.8, 0.0, 0.6, 0.0])
    np.testing.assert_allclose(evidence(ids, scores, 6, view_class, 2, view_share=0.0), [1.0, 0.0, 0.8, 0.0, 0.6, 0.0])
    # half of each: pooled 1, 0, 0.8, 0.6 and own 1, 1, 0, 0 (0.7 past view 0's share) for ids 0, 1, 2, 4
    np.testing.assert_allclose(evidence(ids, scores, 6, view_class, 2, view_share=0.5), [1.0, 0.5, 0.4, 0.0, 0.3, 0.0])


def _queries(truth_ids: np.ndarray, decoy_ids: np.ndarray, confuse: np.ndarray, k: int = 3):
    """Top-k lists where the true keyframe is first, except on `confuse` frames where a decoy wins."""
    q = len(truth_ids)
    ids = np.zeros((q, k), np.int64)
    scores = np.tile(np.array([0.8, 0.7, 0.6], np.float32)[:k], (q, 1))
    for t in range(q):
        others = [m for m in (decoy_ids[t], (truth_ids[t] + 20) % 80, (truth_ids[t] + 40) % 80) if m != truth_ids[t]]
        if confuse[t]:
            ids[t] = [decoy_ids[t], truth_ids[t], others[1]][:k]
        else:
            ids[t] = [truth_ids[t], *others[:k - 1]]
    return ids, scores


@pytest.mark.parametrize("substeps", [1, 3])
def test_filter_recovers_confused_frames_along_a_drive(substeps):
    drive, kf, pos = _map(40)
    ch = map_chains(drive, kf, pos, gap=26, substeps=substeps)
    # the car drives drive a's street at 10 m/s, one query each 0.5 s (one keyframe per query)
    truth = 2 * np.arange(30)  # ids of drive a's keyframes 0..29
    rng = np.random.default_rng(0)
    decoys = 2 * rng.integers(0, 40, 30) + 1  # look-alike places on drive b
    confuse = np.zeros(30, bool)
    confuse[[5, 9, 12, 13, 20, 27]] = True
    ids, scores = _queries(truth, decoys, confuse)
    stamps = (np.arange(30) * 0.5e9).astype(np.int64)
    assert (ids[:, 0] == truth).sum() == 24  # each image alone: 24 / 30
    out, out_scores = filter_matches(ids, scores, stamps, ch, _params(window=8, jump=1.0))
    assert out.shape == (30, 3)
    assert (out[:, 0] == truth).sum() == 30  # with the filter: every frame on drive a's chain
    assert np.all(np.diff(out_scores, axis=1) <= 0)  # ranked best first


def test_filter_follows_a_jump_to_another_drive():
    drive, kf, pos = _map(40)
    ch = map_chains(drive, kf, pos, gap=26)
    # 15 frames on drive a, then the car turns into drive b's street (ids 2k+1) at keyframe 10
    truth = np.concatenate([2 * np.arange(15), 2 * np.arange(10, 25) + 1])
    ids, scores = _queries(truth, (truth + 2) % 80, np.zeros(30, bool))
    stamps = (np.arange(30) * 0.5e9).astype(np.int64)
    out, _ = filter_matches(ids, scores, stamps, ch, _params(window=8, jump=1.0))
    wrong = np.flatnonzero(out[:, 0] != truth)
    assert wrong.tolist() in ([], [15], [15, 16])  # re-localised within two frames of the turn
    assert (out[17:, 0] == truth[17:]).all()


def test_motion_band_comes_from_stamps():
    drive, kf, pos = _map(40)
    ch = map_chains(drive, kf, pos, gap=26)
    # frame 1 comes 0.05 s after frame 0: at 30 m/s at most 1.5 m, so one keyframe (5 m) at most
    ids = np.array([[0, 1, 3], [10, 2, 5]], np.int64)  # keyframe id 10 is 25 m along drive a from id 0
    scores = np.array([[0.9, 0.5, 0.4], [0.9, 0.85, 0.4]], np.float32)
    params = _params(window=10, jump=5.0)
    fast = filter_matches(ids, scores, np.array([0, 50_000_000]), ch, params)[0]
    assert fast[1, 0] == 2  # id 2 (5 m on) is reachable, id 10 (25 m) is not worth the jump
    slow = filter_matches(ids, scores, np.array([0, 2_000_000_000]), ch, params)[0]
    assert slow[1, 0] == 10  # after 2 s, 25 m is within the band and its evidence wins


def _brute_smooth(ids, scores, stamps, ch, p, links=None):
    """Reference smoother: every forward and backward array kept, bands by explicit loops.

    Moving d slots (in time order) along a chain whose car drives the other way (``ch.forward_step``
    times d < 0) costs ``p.reverse_cost`` per slot on top of the step cost. ``links`` = (positions,
    camera quaternions xyzw) of the rows: each linked pair is also a transition, costing ``p.link_cost``
    plus the step and reverse costs of the distance it carries the car along the view it leaves
    (positions projected on that view's optical axis, in keyframe spacings)."""
    gamma = 1.0 - 1.0 / p.window
    valid = ch.id_at >= 0
    L, Q = len(ch.id_at), len(stamps)
    E = np.zeros((Q, L))
    for q in range(Q):
        E[q, ch.slot_of] = evidence(ids[q], scores[q], len(ch.slot_of), ch.view_class, ch.n_views, p.view_share)

    def move_cost(d, m):
        against = ch.forward_step is not None and d * int(ch.forward_step[m]) < 0
        return p.step_cost * abs(d) + (p.reverse_cost * abs(d) if against else 0.0)

    linked = []
    if links is not None:
        from scipy.spatial.transform import Rotation

        pos, quat = links
        axis = Rotation.from_quat(quat).as_matrix()[:, :, 2]
        lk = ch.links
        linked = [(int(lk.sources[k, r]), int(lk.targets[r])) for k, r in zip(*np.nonzero(lk.sources >= 0))]

    def link_cost(frm_slot, to_slot):
        i, j = ch.id_at[frm_slot], ch.id_at[to_slot]
        d = float((pos[j] - pos[i]) @ axis[i]) / ch.spacing_m
        return p.link_cost + p.step_cost * abs(d) + p.reverse_cost * max(-d, 0.0)

    def one_pass(order, backward):
        out, a, prev = np.zeros((Q, L)), None, None
        for q in order:
            if a is None:
                a = np.where(valid, E[q], -1e9)
            else:
                band = int(min(p.max_band, np.ceil(p.max_speed_mps * abs(stamps[q] - stamps[prev]) * 1e-9 / ch.spacing_m)))
                # forward: the car came from m + j to m (moved -j); backward: it goes on from m to m + j
                stay = np.array([max(a[m + j] - move_cost(j if backward else -j, m) for j in range(-band, band + 1)
                                     if 0 <= m + j < L) for m in range(L)])
                for s_slot, t_slot in linked:
                    # forward: the car went from s to t; backward: from t (now) on to s (next in time)
                    frm, to = (t_slot, s_slot) if backward else (s_slot, t_slot)
                    stay[t_slot] = max(stay[t_slot], a[s_slot] - link_cost(frm, to))
                a = np.where(valid, E[q] + gamma * np.maximum(stay, a.max() - p.jump / gamma), -1e9)
                a = a - a[valid].max()
            out[q], prev = a, q
        return out

    M = one_pass(range(Q), False) + one_pass(range(Q - 1, -1, -1), True) - E
    return np.where(valid, M, -1e9)


def test_smoother_sees_the_future_where_the_causal_filter_cannot():
    drive, kf, pos = _map(40)
    ch = map_chains(drive, kf, pos, gap=26)
    truth = 2 * np.arange(30)
    rng = np.random.default_rng(1)
    decoys = 2 * rng.integers(0, 40, 30) + 1
    confuse = np.zeros(30, bool)
    confuse[[0, 9, 17]] = True  # the first frame has no past to correct it
    ids, scores = _queries(truth, decoys, confuse)
    stamps = (np.arange(30) * 0.5e9).astype(np.int64)
    causal = filter_matches(ids, scores, stamps, ch, _params(window=8, jump=1.0, mode="causal"))[0]
    assert causal[0, 0] == decoys[0]  # frame 0 alone: the decoy wins
    smooth = filter_matches(ids, scores, stamps, ch, _params(window=8, jump=1.0, mode="smooth"))[0]
    assert (smooth[:, 0] == truth).sum() == 30


def test_smoother_blocks_match_a_full_forward_backward_pass():
    drive, kf, pos = _map(12)
    ch = map_chains(drive, kf, pos, gap=4)
    rng = np.random.default_rng(3)
    for q_count in (1, 7, 23):  # 23: blocks of 5 with a short last block
        ids = np.stack([rng.permutation(24)[:5] for _ in range(q_count)])
        scores = np.sort(rng.random((q_count, 5)).astype(np.float32), axis=1)[:, ::-1]
        stamps = np.sort(rng.integers(0, 20_000_000_000, q_count))
        p = _params(window=6, jump=2.0, max_speed_mps=12.0, max_band=3, step_cost=0.1, mode="smooth")
        got = filter_matches(ids, scores, stamps, ch, p, k=1)[0]
        M = _brute_smooth(ids, scores, stamps, ch, p)
        # the chosen keyframe is a best one of the reference's (ties: either)
        best = M.max(axis=1)
        np.testing.assert_allclose(M[np.arange(q_count), ch.slot_of[got[:, 0]]], best, atol=1e-5)


def test_smoother_against_reverse_motion_matches_the_reference():
    """Two views per keyframe (chains driven up and down) and a reverse cost: the smoother, whose backward
    pass swaps the two directions' costs, picks a best keyframe of the explicit reference."""
    drive, kf, pos = _map(12)
    view = np.where(np.arange(len(drive)) % 4 < 2, 0.0, 180.0)
    ch = map_chains(drive, kf, pos, gap=4, view_yaw_deg=view)
    assert sorted(set(ch.forward_step.tolist())) == [-1, 0, 1]  # 0: the gaps
    rng = np.random.default_rng(5)
    for q_count in (7, 23):
        ids = np.stack([rng.permutation(24)[:5] for _ in range(q_count)])
        scores = np.sort(rng.random((q_count, 5)).astype(np.float32), axis=1)[:, ::-1]
        stamps = np.sort(rng.integers(0, 20_000_000_000, q_count))
        for cost in (0.3, 1.0):
            p = _params(window=6, jump=2.0, max_speed_mps=12.0, max_band=3, step_cost=0.1, mode="smooth",
                        reverse_cost=cost)
            got = filter_matches(ids, scores, stamps, ch, p, k=1)[0]
            M = _brute_smooth(ids, scores, stamps, ch, p)
            np.testing.assert_allclose(M[np.arange(q_count), ch.slot_of[got[:, 0]]], M.max(axis=1), atol=1e-5)


def test_band_max_charges_motion_against_the_chain():
    a = np.array([0.0, 5.0, 0.0, 0.0, 9.0, 0.0])
    up, down = np.zeros(6, bool), np.ones(6, bool)  # a chain driven up: moving down costs 2 per keyframe more
    np.testing.assert_allclose(band_max(a, 2, 1.0, reverse=(up, down, 2.0)), [2.0, 5.0, 4.0, 6.0, 9.0, 8.0])
    np.testing.assert_allclose(band_max(a, 2, 1.0, reverse=(down, up, 2.0)), [4.0, 5.0, 7.0, 8.0, 9.0, 6.0])
    np.testing.assert_allclose(band_max(a, 2, 1.0, reverse=(up, up, 2.0)), band_max(a, 2, 1.0))


def test_band_max_with_step_cost():
    a = np.array([0.0, 5.0, 0.0, 0.0, 9.0, 0.0])
    np.testing.assert_allclose(band_max(a, 2, 1.0), [4.0, 5.0, 7.0, 8.0, 9.0, 8.0])
    np.testing.assert_allclose(band_max(a, 1, 0.0), [5.0, 5.0, 5.0, 9.0, 9.0, 9.0])
    np.testing.assert_allclose(band_max(a, 0, 1.0), a)


def test_band_max_with_a_speed_prior():
    a = np.array([0.0, 5.0, 0.0, 0.0, 9.0, 0.0])
    # expect 1 keyframe per query: staying costs 0.5, one step 0, two steps 0.5 (and 0.1 per step moved)
    got = band_max(a, 2, 0.1, 0.5, 1.0)
    want = [max(a[m + j] - 0.1 * abs(j) - 0.5 * abs(abs(j) - 1.0) for j in range(-2, 3) if 0 <= m + j < 6) for m in range(6)]
    np.testing.assert_allclose(got, want)
    np.testing.assert_allclose(got[[0, 3]], [4.9, 8.9])


def test_path_speed_is_local_and_skips_jumps():
    stamps = (np.arange(12) * 0.5e9).astype(np.int64)
    slots = np.array([0, 1, 2, 3, 4, 4, 4, 4, 50, 51, 52, 53])  # moving, stopped, a jump, moving
    v = path_speed(slots, stamps, half_window=1, max_step=3)
    np.testing.assert_allclose(v[[1, 2, 6, 10]], [2.0, 2.0, 0.0, 2.0])  # keyframes per second
    assert (v[7], v[8]) == (0.0, 2.0)  # the jump between them is left out of both windows
    np.testing.assert_allclose(path_speed(slots, stamps, 100, 3), 7 / 5.0)  # 7 keyframes in 5 s of steps


def test_speed_prior_keeps_the_path_off_look_alike_neighbours():
    drive, kf, pos = _map(60)
    ch = map_chains(drive, kf, pos, gap=26)
    # the car passes one keyframe per query; on two stretches the images prefer the keyframe two ahead
    # (or behind) by a hair, as overlapping views do on the demo
    truth = 2 * (np.arange(40) + 3)
    ids, scores = np.zeros((40, 5), np.int64), np.zeros((40, 5), np.float32)
    for t in range(40):
        off = [2, 0, 1, 3, -1] if 15 <= t < 22 else [-2, 0, -1, 1, -3] if 28 <= t < 33 else [0, 1, -1, 2, -2]
        ids[t] = [2 * (t + 3 + o) for o in off]
        scores[t] = [0.9, 0.88 if off[0] else 0.85, 0.8, 0.7, 0.6]
    stamps = (np.arange(40) * 0.5e9).astype(np.int64)
    plain = filter_matches(ids, scores, stamps, ch, _params(window=8, mode="smooth"))[0][:, 0]
    prior = filter_matches(ids, scores, stamps, ch, _params(window=8, mode="smooth", speed_cost=0.4,
                                                                   speed_window=10))[0][:, 0]
    assert (plain == truth).sum() == 28 and (prior == truth).sum() == 38


def _loop_map(n: int = 40, radius_m: float = 31.8):
    """One mapped drive around a circle (n keyframes ~5 m apart) that ends where it started."""
    ang = 2 * np.pi * np.arange(n) / n
    pos = np.stack([radius_m * np.cos(ang), radius_m * np.sin(ang), np.zeros(n)], axis=1)
    return np.array(["loop"] * n), np.arange(n), pos


def test_a_loop_drive_closes_its_chain_and_an_open_one_does_not():
    drive, kf, pos = _loop_map()
    ch = map_chains(drive, kf, pos, gap=26)
    assert ch.loops == ((0, 39),)
    # the same street driven only half way round: its ends are 64 m apart, not a loop
    half = map_chains(drive[:20], kf[:20], pos[:20], gap=26)
    assert half.loops == ()
    # two views of one loop drive: two closed chains, 26 empty slots apart
    views = map_chains(np.repeat(drive, 2), np.repeat(kf, 2), np.repeat(pos, 2, axis=0), gap=26,
                       view_yaw_deg=np.tile([0.0, 180.0], 40))
    assert views.loops == ((0, 39), (66, 105))


@pytest.mark.parametrize("substeps", [1, 3])
def test_filter_follows_a_drive_across_the_start_of_a_mapped_loop(substeps):
    drive, kf, pos = _loop_map()
    # the car drives the loop against its direction from keyframe 10 down through 0 on to 25 (one per query)
    truth = (10 - np.arange(26)) % 40
    decoys = np.random.default_rng(1).integers(0, 40, 26)
    confuse = np.zeros(26, bool)
    confuse[[9, 10, 11, 13]] = True  # around the wrap a look-alike place wins, the truth comes second
    ids = np.zeros((26, 3), np.int64)
    scores = np.tile(np.array([0.8, 0.7, 0.6], np.float32), (26, 1))
    for t in range(26):
        far = (truth[t] + 20) % 40
        ids[t] = [decoys[t], truth[t], far] if confuse[t] else [truth[t], far, (truth[t] + 13) % 40]
    stamps = (np.arange(26) * 0.5e9).astype(np.int64)
    assert (ids[:, 0] == truth).sum() == 22  # each image alone
    for mode in ("smooth", "causal"):
        params = _params(window=8, jump=1.0, mode=mode)
        out, _ = filter_matches(ids, scores, stamps, map_chains(drive, kf, pos, gap=26, substeps=substeps), params)
        assert (out[:, 0] == truth).all(), mode
        # without the link the chain's two ends are strangers: frames just past the wrap go wrong
        open_chain = map_chains(drive, kf, pos, gap=26, substeps=substeps)
        open_chain.loops = ()
        out_open, _ = filter_matches(ids, scores, stamps, open_chain, params)
        assert (out_open[:, 0] != truth).sum() == 2, mode


def test_localize_lays_the_map_out_with_the_configured_substeps():
    from types import SimpleNamespace

    from stages.localize.links import with_links
    from stages.localize.run import sequence_filter

    pos, _x, ids, scores, stamps = _paced_lists(3)
    n = len(pos)
    quat = np.tile(np.array([0.5, -0.5, 0.5, -0.5]), (n, 1))  # optical axis along +x: the drive's heading
    lmap = SimpleNamespace(drive=np.array(["a"] * n), keyframe_index=np.arange(n), positions=pos,
                           view_yaw_deg=np.zeros(n), pose=np.hstack([pos, quat]),
                           manifest=SimpleNamespace(view_empty_fraction=None))
    plan = SimpleNamespace(stamps_ns=stamps)
    for substeps in (1, 3):
        params = SequenceParams(window=20, mode="smooth", substeps=substeps)
        _, got = sequence_filter(plan, lmap, scores, ids, params)
        chains = with_links(map_chains(lmap.drive, lmap.keyframe_index, pos, gap=26, substeps=substeps), pos, quat,
                            params.link_radius_keyframes, params.link_max_angle_deg)
        want, _ = filter_matches(ids, scores, plan.stamps_ns, chains, params, k=10)
        np.testing.assert_array_equal(got, want)
        if substeps == 1:
            whole = got
    assert (whole[:, 0] != got[:, 0]).sum() > 5  # the two layouts do differ on this drive


def _gap_after_one_move(substeps: int, start: int, params: SequenceParams) -> float:
    """Frame 0 sees keyframe ``start``, frame 1 keyframe 5 (keyframe 20 last in its list), one second apart,
    on a 40-keyframe street: the smoothed score of keyframe 5 minus that of keyframe 20 at frame 1."""
    n = 40
    pos = np.zeros((n, 3))
    pos[:, 0] = 5.0 * np.arange(n)
    ids = np.array([[start, 39], [5, 20]], np.int64)
    scores = np.array([[0.9, 0.4], [0.9, 0.4]], np.float32)
    ch = map_chains(np.array(["a"] * n), np.arange(n), pos, gap=60, substeps=substeps)
    out, sc = filter_matches(ids, scores, np.array([0, 1_000_000_000]), ch, params, k=40)
    assert out[1, 0] == 5
    rank = {int(i): float(s) for i, s in zip(out[1], sc[1])}
    return rank[5] - rank[20]


@pytest.mark.parametrize("substeps", [1, 3])
def test_substeps_charge_per_keyframe_not_per_state(substeps):
    # the path from keyframe 0 to 5 pays 5 keyframes of step cost at any substeps (a third of a spacing
    # less at 3: keyframe 0's evidence also holds one state on, keyframe 5's one state before); charged
    # per state it would cost 3x. Keyframe 20 is best reached by standing still (evidence 0 at frame 0).
    gamma = 1.0 - 1.0 / 10
    moved = 5.0 if substeps == 1 else 13 / 3
    step = _params(window=10, jump=100.0, step_cost=0.1, max_speed_mps=200.0)
    np.testing.assert_allclose(_gap_after_one_move(substeps, 0, step), 1.0 + gamma * (1.0 - 0.1 * moved), atol=1e-6)
    # the same for the reverse cost: from keyframe 10 back to 5 against a 0 deg chain's way; keyframe 20
    # is reached forwards for free
    back = _params(window=10, jump=100.0, reverse_cost=0.1, max_speed_mps=200.0)
    np.testing.assert_allclose(_gap_after_one_move(substeps, 10, back), 1.0 - gamma * 0.1 * moved, atol=1e-6)
