"""Drive routes on the town's street grid: lane-following paths with rounded corners, speed profiles, poses.

The street graph's nodes are the crossings ``(i, j)`` at ``(x_lines[i], y_lines[j])``. A route is a
closed loop of crossings; the vehicle keeps to the right lane (offset to the right of the travel
direction), turns on circular arcs, slows for corners within lateral / longitudinal acceleration limits.

Drives of one town (``drive_plan``):
  * drive 0: a figure-eight loop over 8 streets that crosses itself once (the mapping drive),
  * drive 1: the same loop, same direction, from another start, with a shortcut through a street drive 0
    never takes, another lane position and speed (the localization drive: most of it overlaps drive 0),
  * drive 2: drive 0's loop in the opposite direction (other lane),
  * drive >= 3: a seeded walk over the grid without U-turns.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from stages.simulate.town import LANE_W_M, NX, NY, Town

LOOP_0 = [(0, 1), (0, 3), (2, 3), (2, 0), (4, 0), (4, 2), (1, 2), (1, 1)]
LOOP_1 = [(2, 3), (2, 0), (3, 0), (3, 2), (1, 2), (1, 1), (0, 1), (0, 3)]
SAMPLE_STEP_M = 0.2


@dataclass(frozen=True)
class DrivePlan:
    """What distinguishes one drive of a town: its loop of crossings and how it is driven."""

    corners: list[tuple[int, int]]
    lane_offset_m: float  # right of the street centre line, in the travel direction
    speed_scale: float
    speed_wobble: float  # relative amplitude of slow speed changes along the route
    phase: float


def drive_plan(town: Town, drive: int) -> DrivePlan:
    """The route and driving style of ``drive`` in ``town``."""
    rng = np.random.default_rng([town.seed, 7101, drive])
    lane = LANE_W_M / 2
    if drive == 0:
        return DrivePlan(LOOP_0, lane, 1.0, 0.06, float(rng.uniform(0, 2 * np.pi)))
    if drive == 1:
        return DrivePlan(LOOP_1, lane + 0.45, 0.93, 0.10, float(rng.uniform(0, 2 * np.pi)))
    if drive == 2:
        return DrivePlan(list(reversed(LOOP_0)), lane - 0.2, 1.05, 0.08, float(rng.uniform(0, 2 * np.pi)))
    return DrivePlan(_random_loop(rng), lane + float(rng.uniform(-0.4, 0.4)), float(rng.uniform(0.85, 1.1)),
                     0.1, float(rng.uniform(0, 2 * np.pi)))


def _random_loop(rng: np.random.Generator, min_corners: int = 6, max_tries: int = 200) -> list[tuple[int, int]]:
    """A walk over crossings without U-turns that returns to its start; listed at every crossing."""
    moves = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    for _ in range(max_tries):
        start = (int(rng.integers(NX)), int(rng.integers(NY)))
        path, heading = [start], None
        for _step in range(40):
            i, j = path[-1]
            opts = [m for m in moves if 0 <= i + m[0] < NX and 0 <= j + m[1] < NY
                    and (heading is None or m != (-heading[0], -heading[1]))]
            heading = opts[int(rng.integers(len(opts)))]
            path.append((i + heading[0], j + heading[1]))
            if path[-1] == start and len(path) > 12:
                return _corners_only(path[:-1])
    return LOOP_0


def _corners_only(nodes: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out = []
    n = len(nodes)
    for k in range(n):
        a, b, c = nodes[k - 1], nodes[k], nodes[(k + 1) % n]
        if (b[0] - a[0], b[1] - a[1]) != (c[0] - b[0], c[1] - b[1]):
            out.append(b)
    return out


@dataclass
class LanePath:
    """A closed lane path sampled every SAMPLE_STEP_M: positions, headings, curvature, arc length."""

    xy: np.ndarray  # (N, 2)
    yaw: np.ndarray  # (N,) unwrapped heading (rad)
    curvature: np.ndarray  # (N,) 1/m, signed (left positive)
    s: np.ndarray  # (N,) arc length from the start (m)
    length_m: float  # one lap


def lane_path(town: Town, plan: DrivePlan, right_turn_radius_m: float = 6.0, left_turn_radius_m: float = 10.0) -> LanePath:
    """Offset the loop to the lane, round its corners with arcs, and sample it."""
    P = np.array([[town.x_lines[i], town.y_lines[j]] for i, j in plan.corners], float)
    n = len(P)
    d_out = np.roll(P, -1, axis=0) - P
    d_out /= np.linalg.norm(d_out, axis=1, keepdims=True)
    d_in = np.roll(d_out, 1, axis=0)
    right = lambda d: np.stack([d[:, 1], -d[:, 0]], axis=1)  # noqa: E731
    Q = P + plan.lane_offset_m * (right(d_in) + right(d_out))  # offset-line crossing (90 degree turns)
    turn = np.sign(d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0])  # +1 left
    R = np.where(turn > 0, left_turn_radius_m, right_turn_radius_m)
    A = Q - d_in * R[:, None]  # arc start (end of the straight into the corner)
    B = Q + d_out * R[:, None]  # arc end
    pieces_xy, pieces_yaw, pieces_k = [], [], []
    for k in range(n):
        # arc at corner k, then the straight to corner k+1
        left_n = np.array([-d_in[k, 1], d_in[k, 0]])
        C = A[k] + turn[k] * R[k] * left_n
        a0 = np.arctan2(A[k, 1] - C[1], A[k, 0] - C[0])
        sweep = turn[k] * np.pi / 2
        m = max(2, int(np.ceil(abs(sweep) * R[k] / SAMPLE_STEP_M)))
        ang = a0 + sweep * np.arange(m) / m
        pieces_xy.append(C + R[k] * np.stack([np.cos(ang), np.sin(ang)], axis=1))
        yaw0 = np.arctan2(d_in[k, 1], d_in[k, 0])
        pieces_yaw.append(yaw0 + sweep * np.arange(m) / m)
        pieces_k.append(np.full(m, turn[k] / R[k]))
        nxt = (k + 1) % n
        seg = A[nxt] - B[k]
        L = float(np.linalg.norm(seg))
        m = max(1, int(np.ceil(L / SAMPLE_STEP_M)))
        f = np.arange(m) / m
        pieces_xy.append(B[k] + f[:, None] * seg)
        pieces_yaw.append(np.full(m, np.arctan2(d_out[k, 1], d_out[k, 0])))
        pieces_k.append(np.zeros(m))
    xy = np.concatenate(pieces_xy)
    yaw = np.unwrap(np.concatenate(pieces_yaw))
    step = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step[:-1])])
    # start mid-way along the first straight, not inside a corner
    start = int(np.searchsorted(s, s[len(pieces_xy[0])] + 0.5 * np.linalg.norm(A[1 % n] - B[0])))
    roll = lambda a: np.roll(a, -start, axis=0)  # noqa: E731
    yaw = np.unwrap(roll(yaw))
    step = roll(step)
    s = np.concatenate([[0.0], np.cumsum(step[:-1])])
    return LanePath(roll(xy), yaw, roll(np.concatenate(pieces_k)), s, float(step.sum()))


@dataclass
class Trajectory:
    """Ground-truth motion of base_link: time -> pose, from a lane path and a speed profile."""

    t_s: np.ndarray  # (N,) seconds from the start at each path sample
    s_m: np.ndarray  # (N,) arc length travelled
    xy: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    speed_mps: np.ndarray
    duration_s: float
    length_m: float

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """``T_world_base`` (N, 4, 4) at times ``t_s`` (s from the start), linearly interpolated."""
        t = np.clip(np.asarray(t_s, float), 0.0, self.t_s[-1])
        x = np.interp(t, self.t_s, self.xy[:, 0])
        y = np.interp(t, self.t_s, self.xy[:, 1])
        yaw = np.interp(t, self.t_s, self.yaw)
        pitch = np.interp(t, self.t_s, self.pitch)
        roll = np.interp(t, self.t_s, self.roll)
        T = np.zeros((len(t), 4, 4))
        T[:, :3, :3] = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()  # Rz Ry Rx
        T[:, 0, 3], T[:, 1, 3] = x, y
        T[:, 3, 3] = 1.0
        return T

    def speed_at(self, t_s: np.ndarray) -> np.ndarray:
        """Forward speed (m/s) at times ``t_s``."""
        return np.interp(np.asarray(t_s, float), self.t_s, self.speed_mps)


def trajectory(path: LanePath, plan: DrivePlan, speed_mps: float = 10.0, length_m: float | None = None,
               a_lat_mps2: float = 2.5, a_acc_mps2: float = 1.5, a_dec_mps2: float = 2.5) -> Trajectory:
    """Drive ``path`` (lapping as needed) for ``length_m`` (default one lap) with a smooth speed profile."""
    length = path.length_m if length_m is None else float(length_m)
    laps = int(np.ceil(length / path.length_m)) + 1
    n = len(path.s)
    idx = np.tile(np.arange(n), laps)
    s = (np.arange(laps)[:, None] * path.length_m + path.s[None]).ravel()
    keep = s <= length + SAMPLE_STEP_M
    # a route that turns through a corner of zero length repeats a point: one sample per place, or the
    # time steps below have a zero and the body's pitch (from the acceleration) is NaN
    keep &= np.concatenate([[True], np.diff(s) > 1e-9])
    idx, s = idx[keep], s[keep]
    xy, kappa = path.xy[idx], path.curvature[idx]
    yaw = np.unwrap(path.yaw[idx])
    v_nom = speed_mps * plan.speed_scale * (1.0 + plan.speed_wobble * np.sin(2 * np.pi * s / 380.0 + plan.phase))
    v = np.minimum(v_nom, np.sqrt(a_lat_mps2 / np.maximum(np.abs(kappa), 1e-6)))
    ds = np.diff(s)
    v[0] = min(v[0], 0.6 * v_nom[0])  # starts rolling, not at full speed
    for i in range(len(v) - 1):  # acceleration limit, forward pass
        v[i + 1] = min(v[i + 1], np.sqrt(v[i] ** 2 + 2 * a_acc_mps2 * ds[i]))
    for i in range(len(v) - 2, -1, -1):  # braking limit, backward pass
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * a_dec_mps2 * ds[i]))
    v = np.maximum(v, 0.5)
    t = np.concatenate([[0.0], np.cumsum(2 * ds / (v[:-1] + v[1:]))])
    a_long = np.gradient(v, t)
    a_lat = v ** 2 * kappa
    # body pitches back when accelerating and rolls out of turns (small, KITTI-like)
    pitch = -0.006 * a_long + 0.002 * np.sin(2 * np.pi * s / 23.0)
    roll = -0.008 * a_lat + 0.0015 * np.sin(2 * np.pi * s / 17.0 + 1.0)
    return Trajectory(t, s, xy, yaw, pitch, roll, v, float(t[-1]), float(s[-1]))
