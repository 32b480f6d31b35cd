"""Links between the chains of different mapped drives: which rows they join, and the path they let the smoother take."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.config import LocalizeConfig
from schemas.errors import ConfigError
from stages.localize.links import chain_links, no_links, with_links
from stages.localize.sequence import SequenceParams, filter_matches, map_chains

# camera axes in the world for a car heading along +x (optical axis z = +x, image x = -y, image y = -z)
_R_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _quat(heading_deg: np.ndarray) -> np.ndarray:
    """(N, 4) xyzw camera rotations of cars heading ``heading_deg`` (0 = +x) in the ground plane."""
    yaw = Rotation.from_euler("z", np.asarray(heading_deg, np.float64)[:, None], degrees=True)
    return (yaw * Rotation.from_matrix(_R_FORWARD)).as_quat()


def _street_map():
    """Drive a: x 0..95 heading +x at y 0. Drive b: the same street a lane over (y 3.3), same heading, x 50..145.
    Drive c: the lane over driven the other way (heading 180), x 145..50. One view per keyframe, 5 m apart."""
    xa, xb = np.arange(0.0, 100.0, 5.0), np.arange(50.0, 150.0, 5.0)
    drive = np.array(["a"] * len(xa) + ["b"] * len(xb) + ["c"] * len(xb))
    kf = np.concatenate([np.arange(len(xa)), np.arange(len(xb)), np.arange(len(xb))])
    pos = np.zeros((len(drive), 3))
    pos[:, 0] = np.concatenate([xa, xb, xb[::-1]])
    pos[len(xa):, 1] = 3.3
    heading = np.concatenate([np.zeros(len(xa) + len(xb)), np.full(len(xb), 180.0)])
    return drive, kf, pos, _quat(heading)


def _linked_pairs(chains) -> set[tuple[int, int]]:
    """(source id, target id) of every link."""
    L = chains.links
    return {(int(chains.id_at[s]), int(chains.id_at[d])) for d, row in zip(L.targets, L.sources.T) for s in row if s >= 0}


def test_links_join_drives_that_look_the_same_way_and_nothing_else():
    drive, kf, pos, quat = _street_map()
    ch = with_links(map_chains(drive, kf, pos, gap=26), pos, quat, radius_keyframes=1.6, max_angle_deg=60.0)
    pairs = _linked_pairs(ch)
    assert pairs, "drives a and b share x 50..95: they must be linked"
    for s, d in pairs:
        assert drive[s] != drive[d], "one straight drive has no link to itself: its band moves along it"
        assert "c" not in (drive[s], drive[d]), "the lane driven the other way is a turn on the spot, not a link"
        assert np.linalg.norm(pos[s] - pos[d]) <= 1.6 * 5.0 + 1e-9
    # every keyframe of a on the shared stretch reaches b, and back; a's first keyframes (x < 42) reach nothing
    a_shared = np.flatnonzero((drive == "a") & (pos[:, 0] >= 50.0))
    assert all(any(s == i and drive[d] == "b" for s, d in pairs) for i in a_shared)
    assert all(any(d == i and drive[s] == "b" for s, d in pairs) for i in a_shared)
    assert not any(pos[s, 0] < 42.0 for s, _ in pairs if drive[s] == "a")
    # at most the 3 nearest into each row
    for i in range(len(drive)):
        assert sum(1 for s, d in pairs if d == i) <= 3


def test_a_loop_passing_the_same_street_twice_links_its_two_stretches():
    # one drive: along +x at y 0 (keyframes 0..9), up, back along -x at y 40, down and along +x again at y 1
    x = np.arange(0.0, 50.0, 5.0)
    legs = [np.stack([x, np.zeros_like(x)], 1), np.stack([np.full(8, 50.0), np.arange(0.0, 40.0, 5.0)], 1),
            np.stack([x[::-1], np.full(10, 40.0)], 1), np.stack([np.zeros(8), np.arange(40.0, 0.0, -5.0)], 1),
            np.stack([x, np.full(10, 1.0)], 1)]
    xy = np.concatenate(legs)
    heading = np.concatenate([np.zeros(10), np.full(8, 90.0), np.full(10, 180.0), np.full(8, 270.0), np.zeros(10)])
    n = len(xy)
    pos = np.concatenate([xy, np.zeros((n, 1))], 1)
    ch = with_links(map_chains(np.array(["a"] * n), np.arange(n), pos, gap=26), pos, _quat(heading), 1.6, 60.0)
    pairs = _linked_pairs(ch)
    assert (0, 36) in pairs and (36, 0) in pairs  # the same place, same heading, 36 keyframes apart
    assert all(abs(s - d) >= 3 for s, d in pairs)  # chain neighbours are the band's, not links


def test_apply_is_the_max_over_incoming_links():
    rng = np.random.default_rng(3)
    drive, kf, pos, quat = _street_map()
    ch = with_links(map_chains(drive, kf, pos, gap=26), pos, quat, 1.6, 60.0)
    a = rng.normal(size=len(ch.id_at))
    out = rng.normal(size=len(ch.id_at))
    want = out.copy()
    for s, d in _linked_pairs(ch):
        want[ch.slot_of[d]] = max(want[ch.slot_of[d]], a[ch.slot_of[s]] - 0.5)
    assert not np.allclose(want, out)  # some link raises some slot
    ch.links.apply(a, out, 0.5)
    np.testing.assert_allclose(out, want)


def test_no_links_when_switched_off_or_alone():
    drive, kf, pos, quat = _street_map()
    ch = map_chains(drive, kf, pos, gap=26)
    assert len(with_links(ch, pos, quat, 0.0, 60.0).links) == 0
    assert len(chain_links(ch.slot_of, ch.chain_of, pos, np.zeros((len(pos), 3)), 0.0, 60.0, 3)) == 0
    assert len(no_links()) == 0


def _handover_queries(n_queries: int, truth: np.ndarray, rng: np.random.Generator):
    """Top-3 lists: the true keyframe first, then two random others."""
    ids = np.stack([np.concatenate([[t], rng.choice(np.setdiff1d(np.arange(40), [t]), 2, replace=False)]) for t in truth])
    scores = np.tile(np.array([0.8, 0.7, 0.6], np.float32), (n_queries, 1))
    return ids.astype(np.int64), scores


def test_causal_filter_follows_the_car_onto_the_next_drive_at_once():
    # drive a maps x 0..95, drive b x 100..195 (one street, heading +x); the car drives it all, a keyframe a query
    drive = np.array(["a"] * 20 + ["b"] * 20)
    kf = np.concatenate([np.arange(20), np.arange(20)])
    pos = np.zeros((40, 3))
    pos[:, 0] = np.arange(40) * 5.0
    quat = _quat(np.zeros(40))
    truth = np.arange(40)
    stamps = (np.arange(40) * 0.5e9).astype(np.int64)
    params = SequenceParams(window=20, search_k=3, mode="causal")
    plain = map_chains(drive, kf, pos, gap=26)
    linked = with_links(plain, pos, quat, params.link_radius_keyframes, params.link_max_angle_deg)
    right = {}
    for name, ch in (("plain", plain), ("linked", linked)):
        hits = []
        for seed in range(5):
            ids, scores = _handover_queries(40, truth, np.random.default_rng(seed))
            out, _ = filter_matches(ids, scores, stamps, ch, params, k=1)
            hits.append(int((out[20:, 0] == truth[20:]).sum()))
        right[name] = min(hits)
    # without the link the jump costs sequence_jump: the filter stays on a's last keyframe for several queries
    assert right["linked"] >= 19, right
    assert right["plain"] <= right["linked"] - 4, right


def test_link_settings_are_checked_at_load():
    for bad in ({"sequence_link_radius_keyframes": -1.0}, {"sequence_link_max_angle_deg": 0.0},
                {"sequence_link_max_angle_deg": 200.0}, {"sequence_link_cost": -0.1}):
        try:
            LocalizeConfig(**bad)
        except ConfigError as exc:
            assert "localize.sequence_link" in str(exc)
        else:
            raise AssertionError(f"{bad} was accepted")


def test_a_street_mapped_by_many_drives_keeps_a_few_links_per_view():
    # 300 drives over the same 10 keyframes (a lane's width of spread): 3000 rows all within reach of each
    # other; each row still gets its 3 nearest links, from other drives at its own station
    drives, per = 300, 10
    rng = np.random.default_rng(5)
    drive = np.repeat(np.arange(drives).astype(str), per)
    kf = np.tile(np.arange(per), drives)
    pos = np.zeros((drives * per, 3))
    pos[:, 0] = 5.0 * kf
    pos[:, 1] = np.repeat(rng.uniform(0.0, 3.0, drives), per)
    ch = with_links(map_chains(drive, kf, pos, gap=26), pos, _quat(np.zeros(len(pos))), 1.6, 60.0)
    assert ch.links.sources.shape == (3, drives * per)
    assert (ch.links.sources >= 0).all()
    src_pos = pos[ch.id_at[ch.links.sources]]  # (3, N, 3)
    dst_pos = pos[ch.id_at[ch.links.targets]]
    assert np.abs(src_pos[..., 0] - dst_pos[None, :, 0]).max() == 0.0  # the nearest are at the same station


def test_a_link_knows_how_far_it_carries_the_car():
    # drive a heading +x at y 0; drive b the lane over (y 3.3), same heading, keyframes 2 m further on
    xa = np.arange(0.0, 100.0, 5.0)
    drive = np.array(["a"] * 20 + ["b"] * 20)
    kf = np.concatenate([np.arange(20), np.arange(20)])
    pos = np.zeros((40, 3))
    pos[:, 0] = np.concatenate([xa, xa + 2.0])
    pos[20:, 1] = 3.3
    ch = with_links(map_chains(drive, kf, pos, gap=26), pos, _quat(np.zeros(40)), 1.6, 60.0)
    L = ch.links
    for k, r in zip(*np.nonzero(L.sources >= 0)):
        s, t = int(ch.id_at[L.sources[k, r]]), int(ch.id_at[L.targets[r]])
        ahead_m = pos[t, 0] - pos[s, 0]  # along +x, the way both drives' cars drive
        assert abs(L.advance[k, r] - ahead_m / 5.0) < 1e-9
        assert abs(L.advance_back[k, r] + ahead_m / 5.0) < 1e-9
    # 3 nearest links a row: b beside it (0.4 ahead or behind), the next b on (0.6) and the one after (1.4)
    assert {round(float(x), 6) for x in L.advance[L.sources >= 0]} == {-1.4, -0.6, -0.4, 0.4, 0.6, 1.4}
    # passing a link that carries the car 1.4 spacings backwards costs the reverse cost for that distance
    cost = L.move_costs(link_cost=0.5, step_cost=0.05, reverse_cost=1.0)
    back = (L.sources >= 0) & np.isclose(L.advance, -1.4)
    ahead = (L.sources >= 0) & np.isclose(L.advance, 1.4)
    np.testing.assert_allclose(cost[back], 0.5 + 0.05 * 1.4 + 1.4)
    np.testing.assert_allclose(cost[ahead], 0.5 + 0.05 * 1.4)
    np.testing.assert_allclose(L.speed_costs(0.8, 1.0)[ahead], 0.8 * 0.4)


def test_smoother_over_links_matches_the_reference():
    """A map of two drives over one street (and its reverse view): the smoother with links, whose costs
    follow the move each link makes, against an explicit forward-backward pass with every transition."""
    from tests.localize.test_sequence import _brute_smooth

    xa = np.arange(0.0, 60.0, 5.0)
    rows = [(d, i, v) for d in ("a", "b") for i in range(len(xa)) for v in (0.0, 180.0)]
    drive = np.array([r[0] for r in rows])
    kf = np.array([r[1] for r in rows])
    view = np.array([r[2] for r in rows])
    pos = np.zeros((len(rows), 3))
    pos[:, 0] = xa[kf] + np.where(drive == "b", 2.0, 0.0)
    pos[drive == "b", 1] = 3.3
    ch = with_links(map_chains(drive, kf, pos, gap=4, view_yaw_deg=view), pos, _quat(view), 1.6, 60.0)
    assert len(ch.links) > 0
    rng = np.random.default_rng(11)
    n = len(rows)
    for q_count in (9, 17):
        ids = np.stack([rng.permutation(n)[:6] for _ in range(q_count)])
        scores = np.sort(rng.random((q_count, 6)).astype(np.float32), axis=1)[:, ::-1]
        stamps = np.sort(rng.integers(0, 12_000_000_000, q_count))
        p = SequenceParams(window=6, jump=2.0, max_speed_mps=12.0, max_band=3, step_cost=0.1, speed_cost=0.0,
                           search_k=6, mode="smooth", reverse_cost=1.0, link_cost=0.3)
        got = filter_matches(ids, scores, stamps, ch, p, k=1)[0]
        M = _brute_smooth(ids, scores, stamps, ch, p, links=(pos, _quat(view)))
        np.testing.assert_allclose(M[np.arange(q_count), ch.slot_of[got[:, 0]]], M.max(axis=1), atol=1e-5)
