"""The sequence smoother over a map of several views per keyframe: one chain per (drive, view); a drive
against the mapped direction follows the 180 deg chain backwards exactly as naturally as a forward drive
follows the real camera's chain; a U-turn is one jump between the views of a keyframe."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from stages.localize.sequence import SequenceParams, filter_matches, map_chains

N_KF = 60
VIEWS = (0.0, 180.0)
# the smoother as `localize` runs it by default (config localize.*: jump, step and speed costs)
DEFAULT = SequenceParams(window=20, jump=8.0, search_k=50, step_cost=0.05, speed_cost=0.8, speed_window=20, mode="smooth")


def _two_view_map():
    """Two mapped drives on parallel streets 100 m apart, two views per keyframe; rows interleaved."""
    rows = [(d, k, v) for k in range(N_KF) for d in ("a", "b") for v in VIEWS]
    drive = np.array([r[0] for r in rows])
    kf = np.array([r[1] for r in rows])
    view = np.array([r[2] for r in rows], np.float32)
    pos = np.zeros((len(rows), 3))
    pos[:, 0] = 5.0 * kf
    pos[drive == "b", 1] = 100.0
    row_of = {r: i for i, r in enumerate(rows)}
    return drive, kf, view, pos, row_of


def _lists(places, view, row_of, rng, k: int = 8, p_confuse: float = 0.35, p_near: float = 0.0):
    """Per-image top-k lists of a car at keyframes ``places`` seeing view ``view`` of drive a.

    The true row scores best except on confused frames: with probability ``p_near`` the same view two
    keyframes ahead or behind wins (a look-alike neighbour), else up to ``p_confuse`` a random row of the
    map (any drive, keyframe and view); the rest of each list is random rows.
    """
    q = len(places)
    ids, scores = np.zeros((q, k), np.int64), np.zeros((q, k), np.float32)
    for t, p in enumerate(places):
        truth = row_of[("a", int(p), view)]
        others = [row_of[(str(rng.choice(["a", "b"])), int(rng.integers(N_KF)), float(rng.choice(VIEWS)))]
                  for _ in range(3 * k)]
        others = [o for o in dict.fromkeys(others) if o != truth][: k - 1]
        lst = [truth, *others]
        u = rng.random()
        if u < p_near:
            near = row_of[("a", int(np.clip(p + rng.choice([-2, 2]), 0, N_KF - 1)), view)]
            lst = [near, truth, *[o for o in others if o != near]][:k]
        elif u < p_confuse:
            lst[0], lst[1] = lst[1], lst[0]
        ids[t] = lst
        scores[t] = np.sort(rng.uniform(0.5, 0.9, k))[::-1]
    return ids, scores


def _recall(out_ids, places, view, row_of):
    truth = np.array([row_of[("a", int(p), view)] for p in places])
    return float(np.mean(out_ids[:, 0] == truth))


def test_chains_are_one_per_drive_and_view():
    drive, kf, view, pos, row_of = _two_view_map()
    ch = map_chains(drive, kf, pos, gap=3, view_yaw_deg=view)
    assert ch.spacing_m == 5.0  # views of one keyframe share a position: not a 0 m step
    assert len(ch.id_at) == 4 * N_KF + 3 * 3  # four chains, three gaps
    for c, (d, v) in enumerate([("a", 0.0), ("a", 180.0), ("b", 0.0), ("b", 180.0)]):
        slots = ch.slot_of[[row_of[(d, k, v)] for k in range(N_KF)]]
        assert slots.tolist() == list(range(c * (N_KF + 3), c * (N_KF + 3) + N_KF))


def test_a_mirrored_reversed_drive_gets_exactly_the_forward_recall():
    """The reversed drive's lists are the forward one's mirrored (keyframe k -> N-1-k, view 0 <-> 180)."""
    drive, kf, view, pos, row_of = _two_view_map()
    ch = map_chains(drive, kf, pos, gap=26, view_yaw_deg=view)
    mirror = np.empty(len(drive), np.int64)
    for (d, k, v), i in row_of.items():
        mirror[i] = row_of[(d, N_KF - 1 - k, 180.0 - v)]
    fwd_places = np.arange(5, 55)
    stamps = (np.arange(len(fwd_places)) * 0.5e9).astype(np.int64)
    ids, scores = _lists(fwd_places, 0.0, row_of, np.random.default_rng(0))
    fwd = filter_matches(ids, scores, stamps, ch, DEFAULT)[0]
    rev = filter_matches(mirror[ids], scores, stamps, ch, DEFAULT)[0]
    rev_places = N_KF - 1 - fwd_places
    r_img = _recall(ids, fwd_places, 0.0, row_of)
    r_fwd, r_rev = _recall(fwd, fwd_places, 0.0, row_of), _recall(rev, rev_places, 180.0, row_of)
    assert r_img < 0.75 and r_fwd >= 0.95
    assert r_rev == r_fwd
    assert (mirror[fwd[:, 0]] == rev[:, 0]).all()  # the same path, mirrored


def test_reversed_drives_get_the_forward_recall_over_many_draws():
    """Independent noise for each direction: the smoother's recall does not depend on the direction."""
    drive, kf, view, pos, row_of = _two_view_map()
    ch = map_chains(drive, kf, pos, gap=26, view_yaw_deg=view)
    r_img, r_fwd, r_rev = [], [], []
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        speed = rng.choice([1, 2])  # keyframes per query: 10 or 20 m/s at 2 Hz
        start = int(rng.integers(0, 5))
        places = np.arange(start, N_KF - 5, speed)
        stamps = (np.arange(len(places)) * 0.5e9).astype(np.int64)
        for direction, out in (("fwd", r_fwd), ("rev", r_rev)):
            p = places if direction == "fwd" else N_KF - 1 - places
            v = 0.0 if direction == "fwd" else 180.0
            ids, scores = _lists(p, v, row_of, rng, p_confuse=0.6, p_near=0.3)
            r_img.append(_recall(ids, p, v, row_of))
            out.append(_recall(filter_matches(ids, scores, stamps, ch, DEFAULT)[0], p, v, row_of))
    # measured over these and other seeds: per image 0.39-0.43, smoothed 0.99-1.0 both ways
    assert np.mean(r_img) < 0.5
    assert np.mean(r_fwd) >= 0.95 and np.mean(r_rev) >= 0.95
    assert abs(np.mean(r_fwd) - np.mean(r_rev)) <= 0.03


def test_a_u_turn_jumps_to_the_reversed_view_once():
    drive, kf, view, pos, row_of = _two_view_map()
    ch = map_chains(drive, kf, pos, gap=26, view_yaw_deg=view)
    out_places = np.arange(10, 35)  # forward to keyframe 34, turn, back to keyframe 10
    back_places = np.arange(34, 9, -1)
    rng = np.random.default_rng(7)
    ids_f, sc_f = _lists(out_places, 0.0, row_of, rng, p_confuse=0.2)
    ids_b, sc_b = _lists(back_places, 180.0, row_of, rng, p_confuse=0.2)
    ids, scores = np.concatenate([ids_f, ids_b]), np.concatenate([sc_f, sc_b])
    stamps = (np.arange(len(ids)) * 0.5e9).astype(np.int64)
    got = filter_matches(ids, scores, stamps, ch, DEFAULT)[0][:, 0]
    truth = np.array([row_of[("a", int(p), 0.0)] for p in out_places] + [row_of[("a", int(p), 180.0)] for p in back_places])
    wrong = np.flatnonzero(got != truth)
    assert len(wrong) <= 3 and all(abs(w - len(out_places)) <= 2 for w in wrong)  # only right at the turn


def _both_views_listed(places, true_view, row_of, rng, p_wrong_first: float, k: int = 8):
    """Top-k lists where the true row and the other view's row of the same keyframe are the first two
    (the other view first with probability ``p_wrong_first``); then random rows."""
    other_view = 180.0 - true_view
    ids, scores = np.zeros((len(places), k), np.int64), np.zeros((len(places), k), np.float32)
    for t, p in enumerate(places):
        pair = [row_of[("a", int(p), true_view)], row_of[("a", int(p), other_view)]]
        if rng.random() < p_wrong_first:
            pair = pair[::-1]
        rest = [i for i in dict.fromkeys(int(x) for x in rng.integers(0, len(row_of), 3 * k)) if i not in pair]
        ids[t] = (pair + rest)[:k]
        scores[t] = np.sort(rng.uniform(0.5, 0.9, k))[::-1]
    return ids, scores


def test_a_car_does_not_drive_backwards_along_the_wrong_view():
    """A reversed drive whose images match the 0 deg view of the right keyframe a little more often than the
    180 deg one: without the reverse cost the path slides down the 0 deg chain (the car in reverse gear);
    with it, the path takes the 180 deg chain, the way a car seeing that view drives. A forward drive is
    unaffected."""
    drive, kf, view, pos, row_of = _two_view_map()
    ch = map_chains(drive, kf, pos, gap=26, view_yaw_deg=view)
    places = np.arange(54, 5, -1)
    stamps = (np.arange(len(places)) * 0.5e9).astype(np.int64)
    on_back_view = {0.0: [], 1.0: []}
    for seed in range(12):
        ids, scores = _both_views_listed(places, 180.0, row_of, np.random.default_rng(200 + seed), p_wrong_first=0.65)
        for cost in on_back_view:
            got = filter_matches(ids, scores, stamps, ch, replace(DEFAULT, reverse_cost=cost))[0][:, 0]
            on_back_view[cost].append(np.mean(view[got] == 180.0))
            assert np.mean(kf[got] == places) >= 0.9 and (drive[got] == "a").all()  # the place is right either way
    # share of frames on the 180 deg chain, measured over seeds 200-219: 0.14 on average without the cost
    # (0.05 over these twelve; single seeds 0-1), 1.0 on every seed with it
    assert np.mean(on_back_view[0.0]) < 0.4
    assert np.mean(on_back_view[1.0]) >= 0.95
    fwd = np.arange(5, 54)
    ids, scores = _both_views_listed(fwd, 0.0, row_of, np.random.default_rng(9), p_wrong_first=0.35)
    got = filter_matches(ids, scores, stamps, ch, replace(DEFAULT, reverse_cost=1.0))[0][:, 0]
    assert np.mean((view[got] == 0.0) & (kf[got] == fwd)) >= 0.95


def test_reverse_cost_is_checked_at_load(run_cli, tmp_path):
    import pytest

    from schemas.config import LocalizeConfig
    from schemas.errors import ConfigError

    with pytest.raises(ConfigError, match=r"localize.sequence_reverse_cost -1.0: give a cost >= 0"):
        LocalizeConfig(sequence_reverse_cost=-1.0)
    code, _out, err = run_cli("config", "--set", "localize.sequence_reverse_cost=-1")
    assert code != 0 and "localize.sequence_reverse_cost -1" in err and "Traceback" not in err


def _rendered_views_score_low(places, true_view, row_of, rng, k: int = 16, p_parked: float = 0.6):
    """Top-k lists where the ``true_view`` rows' scores sit below the other view's across the board.

    Each list holds k/2 rows of each view of drive a or b. The other view's rows score 0.6-0.9: random
    places, plus on ``p_parked`` of the frames the other view's row of keyframe 30 (one place that looks
    a bit like many). The true view's rows score 0.35-0.62: the true row first among them (on 85 % of the
    frames; else a random row of that view), the rest random.
    """
    other = 180.0 - true_view
    ids, scores = np.zeros((len(places), k), np.int64), np.zeros((len(places), k), np.float32)
    half = k // 2
    parked = row_of[("a", 30, other)]
    for t, p in enumerate(places):
        truth = row_of[("a", int(p), true_view)]

        def random_rows(v, n, exclude):
            got = []
            while len(got) < n:
                r = row_of[(str(rng.choice(["a", "b"])), int(rng.integers(N_KF)), v)]
                if r not in exclude and r not in got:
                    got.append(r)
            return got

        low = random_rows(true_view, half - 1, {truth})
        low = [truth, *low] if rng.random() < 0.85 else [*low[:1], truth, *low[1:]]
        high = random_rows(other, half, {parked})
        if rng.random() < p_parked:
            high[int(rng.integers(half))] = parked
        high_s = np.sort(rng.uniform(0.6, 0.9, half))[::-1]
        low_s = np.sort(rng.uniform(0.35, 0.62, half))[::-1]
        ids[t] = high + low
        scores[t] = np.concatenate([high_s, low_s])
    return ids, scores


def test_each_view_gets_its_own_share_of_the_evidence():
    """A reversed drive whose own (180 deg) view scores below the real views of other places in every
    list, as rendered views do against camera images: with one list scaled as a whole the path parks on
    the real view of a place that shows up often; with each view's own share in the evidence (half, the
    default, or alone) it follows the 180 deg chain. A forward drive, whose view scores high, is followed
    at every weight."""
    drive, kf, view, pos, row_of = _two_view_map()
    ch = map_chains(drive, kf, pos, gap=26, view_yaw_deg=view)
    assert ch.n_views == 2 and sorted(set(ch.view_class[view == 180.0])) == [1]
    places = np.arange(54, 5, -1)
    stamps = (np.arange(len(places)) * 0.5e9).astype(np.int64)
    params = replace(DEFAULT, search_k=16)
    right = {0.0: [], 0.5: [], 1.0: []}
    for seed in range(10):
        ids, scores = _rendered_views_score_low(places, 180.0, row_of, np.random.default_rng(300 + seed))
        truth = np.array([row_of[("a", int(p), 180.0)] for p in places])
        for share in right:
            got = filter_matches(ids, scores, stamps, ch, replace(params, view_share=share))[0][:, 0]
            right[share].append(np.mean(got == truth))
    # share of frames on the true row, seeds 300-309 (and 300-339): the whole list only 0.0 on each
    # (0.05 on average over 40, where single seeds reach 1.0); half of each and shares alone 1.0 on all 40
    assert np.mean(right[0.0]) < 0.5
    for share in (0.5, 1.0):
        assert np.mean(right[share]) >= 0.9 and min(right[share]) >= 0.8
    fwd = np.arange(5, 54)
    for share in (0.0, 0.5, 1.0):
        ids, scores = _rendered_views_score_low(fwd, 0.0, row_of, np.random.default_rng(11))
        # the forward drive's own rows score high: swap the two halves' scores
        ids = np.concatenate([ids[:, 8:], ids[:, :8]], axis=1)
        got = filter_matches(ids, scores, stamps, ch, replace(params, view_share=share))[0][:, 0]
        assert np.mean(got == np.array([row_of[("a", int(p), 0.0)] for p in fwd])) >= 0.95
