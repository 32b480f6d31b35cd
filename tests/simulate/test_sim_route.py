"""Town and routes: seeded, a few hundred metres across, drives 0 and 1 overlap, lanes and speeds hold."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from stages.simulate.route import drive_plan, lane_path, trajectory
from stages.simulate.town import LANE_W_M, build_town, parked_cars


def _path(town, drive):
    plan = drive_plan(town, drive)
    return plan, lane_path(town, plan)


def test_town_is_seeded_and_sized(town0):
    again = build_town(0)
    assert np.array_equal(town0.parts.vertices, again.parts.vertices)
    assert np.array_equal(town0.parts.albedo, again.parts.albedo)
    other = build_town(1)
    assert not np.array_equal(town0.x_lines, other.x_lines)
    w, h = town0.size_m
    assert 400 < w < 650 and 300 < h < 520
    assert len(town0.parts.faces) > 50_000
    assert town0.n_groups > 300  # hundreds of buildings and cars, each its own colour group


def test_parked_cars_come_and_go(town0):
    c0, c1 = parked_cars(town0, 0), parked_cars(town0, 1)
    n0, n1 = len(c0.faces) // 36, len(c1.faces) // 36  # 3 boxes of 12 triangles per car
    perm = int(town0.parking[:, 3].sum())
    assert perm < n0 < len(town0.parking) and perm < n1 < len(town0.parking)
    centres0 = {tuple(np.round(v, 2)) for v in c0.vertices.reshape(-1, 24, 3).mean(axis=1)[:, :2]}
    centres1 = {tuple(np.round(v, 2)) for v in c1.vertices.reshape(-1, 24, 3).mean(axis=1)[:, :2]}
    shared = len(centres0 & centres1)
    assert perm <= shared < min(n0, n1)  # permanent cars stay, others differ between drives


def test_drive1_overlaps_drive0_on_most_of_its_length(town0):
    _, p0 = _path(town0, 0)
    _, p1 = _path(town0, 1)
    d, _ = cKDTree(p0.xy).query(p1.xy)
    frac = float(np.mean(d < 10.0))
    assert 0.75 < frac < 0.97, frac  # most of it, not all: drive 1 takes a street drive 0 never does
    assert 1300 < p0.length_m < 1900 and 1100 < p1.length_m < 1800
    # where they overlap, drive 1 keeps 0.45 m further from the centre line than drive 0
    assert np.median(d[d < 10]) == __import__("pytest").approx(0.45, abs=0.05)


def test_drive0_keeps_right_lane_and_crosses_itself(town0):
    _, p = _path(town0, 0)
    xs, ys = town0.x_lines, town0.y_lines
    dx = np.min(np.abs(p.xy[:, 0:1] - xs[None]), axis=1)
    dy = np.min(np.abs(p.xy[:, 1:2] - ys[None]), axis=1)
    straight = np.abs(p.curvature) == 0
    off = np.minimum(dx, dy)[straight]
    assert np.allclose(np.median(off), LANE_W_M / 2, atol=0.01)
    # right-hand traffic: the street centre is on the driver's left on straights
    # a figure-eight: the path passes the same crossing twice, far apart in arc length
    tree = cKDTree(p.xy)
    pairs = tree.query_pairs(4.0, output_type="ndarray")
    gaps = np.abs(p.s[pairs[:, 0]] - p.s[pairs[:, 1]])
    gaps = np.minimum(gaps, p.length_m - gaps)
    assert gaps.max() > 300


def test_speed_profile_limits(town0):
    plan, p = _path(town0, 0)
    tr = trajectory(p, plan, speed_mps=10.0, length_m=2000.0)
    assert abs(tr.length_m - 2000.0) < 0.5  # laps the loop to reach the length
    assert tr.speed_mps.max() < 10.0 * 1.07 and tr.speed_mps.min() > 3.0
    a_lat = tr.speed_mps ** 2 * np.abs(np.interp(tr.s_m % p.length_m, p.s, np.abs(p.curvature)))
    assert a_lat.max() < 2.6
    T = tr.at(np.array([0.0, 10.0, 50.0]))
    assert np.allclose(T[:, :3, :3] @ np.transpose(T[:, :3, :3], (0, 2, 1)), np.eye(3), atol=1e-9)
    assert np.all(np.abs(T[:, 2, 3]) < 1e-9)  # flat ground


def test_every_drive_of_a_town_has_a_finite_strictly_timed_trajectory(town0):
    # drives whose route turns through a corner of zero length repeat a path point (town 0: drives 7, 8,
    # 10, 14, ... of the first 30); a repeated sample gave a zero time step, a NaN pitch and an SVD error
    # in `modalink simulate`
    repeated = 0
    for drive in range(30):
        plan, path = _path(town0, drive)
        repeated += int((np.diff(path.s) <= 1e-9).any())
        tr = trajectory(path, plan, length_m=2 * path.length_m)
        assert np.all(np.diff(tr.t_s) > 0), drive
        assert np.isfinite(tr.pitch).all() and np.isfinite(tr.roll).all(), drive
        T = tr.at(np.linspace(0.0, tr.duration_s, 500))
        assert np.isfinite(T).all() and np.allclose(np.linalg.det(T[:, :3, :3]), 1.0), drive
    assert repeated >= 5  # the case is covered: these routes do repeat a point
