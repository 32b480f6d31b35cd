"""A seeded procedural town: a street grid with jittered spacing, varied blocks and street furniture.

Layout (metres, world frame 'map', z up, flat ground at z = 0): ``NX`` streets along y at ``x_lines`` and
``NY`` streets along x at ``y_lines``, spacing drawn per gap (so blocks differ in size). Each street is
two 3.5 m lanes plus a 2.3 m parking strip on each side, then a raised 0.12 m sidewalk. Between streets
sit blocks of one of several kinds (terraced buildings, detached houses with gaps, towers, a park, a
parking lot, a plaza) drawn per block, so driving along the grid sees a different sequence of heights,
setbacks, colours, gaps, trees and poles at every place. Parked cars are per drive
(:func:`parked_cars`), the rest is static (:func:`build_town`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.simulate import geometry as g
from stages.simulate.geometry import MeshBuilder, MeshParts
from stages.simulate.street_furniture import KERB_H_M, fence, jit, sidewalk_furniture, tree

NX = 5  # streets along y (x = const)
NY = 4  # streets along x (y = const)
LANE_W_M = 3.5
PARK_W_M = 2.3
ROAD_HALF_M = LANE_W_M + PARK_W_M  # kerb line from the street centre
SIDEWALK_W_M = 3.2
OUTER_MARGIN_M = 48.0
TILE_M = 0.0  # ground / road tile size (BVH quality)  # blocks outside the outermost streets, so they have buildings on both sides

FACADE_PALETTE = np.array([
    [0.62, 0.30, 0.22], [0.72, 0.62, 0.48], [0.85, 0.83, 0.78], [0.55, 0.55, 0.56], [0.80, 0.70, 0.45],
    [0.45, 0.52, 0.60], [0.60, 0.70, 0.58], [0.78, 0.52, 0.40], [0.35, 0.33, 0.36], [0.90, 0.88, 0.70],
    [0.52, 0.40, 0.34], [0.70, 0.75, 0.80], [0.82, 0.60, 0.62], [0.40, 0.45, 0.38],
], np.float32)
CAR_PALETTE = np.array([
    [0.85, 0.85, 0.86], [0.08, 0.08, 0.09], [0.45, 0.46, 0.48], [0.62, 0.08, 0.07], [0.10, 0.18, 0.45],
    [0.70, 0.70, 0.72], [0.20, 0.35, 0.22], [0.85, 0.65, 0.10], [0.30, 0.20, 0.15], [0.95, 0.95, 0.95],
], np.float32)


@dataclass
class Town:
    """The static town: mesh parts with per-face attributes, the street grid and the parking spots."""

    seed: int
    parts: MeshParts
    x_lines: np.ndarray  # (NX,) street centre x (m)
    y_lines: np.ndarray  # (NY,) street centre y (m)
    parking: np.ndarray  # (P, 6): x, y, yaw, permanent(0/1), colour index, length (m)
    n_groups: int  # object ids 0..n_groups-1 (buildings, cars) for per-drive colour jitter
    extent_m: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax of the built area

    @property
    def size_m(self) -> tuple[float, float]:
        """Width and depth of the built area (m)."""
        x0, y0, x1, y1 = self.extent_m
        return (x1 - x0, y1 - y0)


def build_town(seed: int) -> Town:
    """Build the static town of ``seed`` (same seed -> same town, bit for bit)."""
    rng = np.random.default_rng([seed, 7001])
    x_lines = np.concatenate([[0.0], np.cumsum(rng.uniform(78.0, 128.0, NX - 1))])
    y_lines = np.concatenate([[0.0], np.cumsum(rng.uniform(72.0, 118.0, NY - 1))])
    x_lines -= x_lines.mean()
    y_lines -= y_lines.mean()
    xmin, xmax = x_lines[0] - OUTER_MARGIN_M, x_lines[-1] + OUTER_MARGIN_M
    ymin, ymax = y_lines[0] - OUTER_MARGIN_M, y_lines[-1] + OUTER_MARGIN_M

    b = MeshBuilder()
    state = {"group": 0}
    _ground_and_roads(b, rng, x_lines, y_lines, (xmin, ymin, xmax, ymax))
    xs = np.concatenate([[xmin], x_lines, [xmax]])
    ys = np.concatenate([[ymin], y_lines, [ymax]])
    kinds = ["terrace", "terrace", "detached", "towers", "mixed", "terrace", "detached", "mixed", "park", "lot", "plaza"]
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            # block rectangle inside the sidewalks; an edge faces a street unless it is the town's outer edge
            bx0 = xs[i] + (ROAD_HALF_M if i > 0 else 0.0)
            bx1 = xs[i + 1] - (ROAD_HALF_M if i + 1 < len(xs) - 1 else 0.0)
            by0 = ys[j] + (ROAD_HALF_M if j > 0 else 0.0)
            by1 = ys[j + 1] - (ROAD_HALF_M if j + 1 < len(ys) - 1 else 0.0)
            street = (j > 0, i + 1 < len(xs) - 1, j + 1 < len(ys) - 1, i > 0)  # south, east, north, west
            b.add(g.box(((bx0 + bx1) / 2, (by0 + by1) / 2), (bx1 - bx0, by1 - by0, KERB_H_M)), g.SIDEWALK,
                  jit(rng, [0.62, 0.61, 0.58], 0.04))
            kind = kinds[int(rng.integers(len(kinds)))]
            _block(b, rng, kind, (bx0 + SIDEWALK_W_M, by0 + SIDEWALK_W_M, bx1 - SIDEWALK_W_M, by1 - SIDEWALK_W_M),
                   street, state)
            sidewalk_furniture(b, rng, (bx0, by0, bx1, by1), street, kind)
    parking = _parking_spots(rng, x_lines, y_lines)
    n_groups = state["group"]
    return Town(seed=seed, parts=b.build(), x_lines=x_lines, y_lines=y_lines, parking=parking,
                n_groups=n_groups + len(parking), extent_m=(float(xmin), float(ymin), float(xmax), float(ymax)))


def parked_cars(town: Town, drive: int) -> MeshParts:
    """The parked cars present during ``drive``: permanent ones always, the others come and go."""
    rng = np.random.default_rng([town.seed, 7002, drive])
    present = (town.parking[:, 3] > 0) | (rng.random(len(town.parking)) < 0.4)
    b = MeshBuilder()
    base_group = town.n_groups - len(town.parking)
    for k in np.flatnonzero(present):
        x, y, yaw, _perm, colour, length = town.parking[k]
        if town.parking[k, 3] == 0:
            # a car that comes and goes is a different car each time (colour)
            colour = rng.integers(len(CAR_PALETTE))
        _car(b, (x, y), yaw, float(length), CAR_PALETTE[int(colour)], base_group + int(k))
    return b.build()


def _ground_and_roads(b: MeshBuilder, rng, x_lines, y_lines, extent) -> None:
    xmin, ymin, xmax, ymax = extent
    pad = 350.0
    b.add(g.ground_rect(xmin - pad, ymin - pad, xmax + pad, ymax + pad, z=-0.03, tile_m=TILE_M), g.GRASS, [0.30, 0.36, 0.20])
    asphalt = [0.20, 0.20, 0.21]
    for x in x_lines:
        b.add(g.ground_rect(x - ROAD_HALF_M, ymin, x + ROAD_HALF_M, ymax, tile_m=TILE_M), g.ASPHALT, asphalt)
    for y in y_lines:
        b.add(g.ground_rect(xmin, y - ROAD_HALF_M, xmax, y + ROAD_HALF_M, tile_m=TILE_M), g.ASPHALT, asphalt)
    white = [0.92, 0.92, 0.90]
    clear = ROAD_HALF_M + 2.0  # keep markings out of the crossings
    for axis, lines, others, lo, hi in ((0, x_lines, y_lines, ymin, ymax), (1, y_lines, x_lines, xmin, xmax)):
        for c in lines:
            cuts = np.concatenate([[lo - clear], others, [hi + clear]])
            for a, z in zip(cuts[:-1], cuts[1:]):
                s0, s1 = a + clear, z - clear
                if s1 - s0 < 4:
                    continue
                dash, gap = 3.0, float(rng.choice([5.0, 6.0, 9.0]))
                s = s0 + rng.uniform(0, gap)
                while s + dash < s1:
                    _marking(b, axis, c, s, s + dash, 0.0, 0.15, white)
                    s += dash + gap
                for side in (-1, 1):  # parking strip edge line
                    _marking(b, axis, c, s0, s1, side * LANE_W_M, 0.12, white)
                if rng.random() < 0.5:  # stop lines / zebra crossings at some ends: strong landmarks
                    for end, d in ((s0, 1), (s1, -1)):
                        if rng.random() < 0.5:
                            for k in range(7):
                                o = -LANE_W_M + 0.5 + k * 1.0
                                _marking(b, axis, c, end + (0.2 if d > 0 else -3.2), end + (3.2 if d > 0 else -0.2),
                                         o, 0.5, white)


def _marking(b: MeshBuilder, axis: int, c: float, s0: float, s1: float, offset: float, width: float, rgb) -> None:
    z = 0.006
    if axis == 0:  # street along y at x = c
        rect = g.ground_rect(c + offset - width / 2, s0, c + offset + width / 2, s1, z)
    else:
        rect = g.ground_rect(s0, c + offset - width / 2, s1, c + offset + width / 2, z)
    b.add(rect, g.MARKING, rgb)


def _block(b: MeshBuilder, rng, kind: str, rect, street, state) -> None:
    x0, y0, x1, y1 = rect
    if x1 - x0 < 6 or y1 - y0 < 6:
        return
    if kind == "park":
        b.add(g.ground_rect(x0, y0, x1, y1, KERB_H_M + 0.002), g.GRASS, jit(rng, [0.28, 0.45, 0.18], 0.15))
        n = int((x1 - x0) * (y1 - y0) / 180)
        for _ in range(n):
            tree(b, rng, (rng.uniform(x0 + 2, x1 - 2), rng.uniform(y0 + 2, y1 - 2)), big=True)
        fence(b, rng, rect, street)
        return
    if kind in ("lot", "plaza"):
        col = [0.28, 0.28, 0.29] if kind == "lot" else [0.66, 0.58, 0.50]
        b.add(g.ground_rect(x0, y0, x1, y1, KERB_H_M + 0.002), g.PAVING, jit(rng, col, 0.08))
        if kind == "lot":
            for _ in range(int((x1 - x0) * (y1 - y0) / 90)):
                c = (rng.uniform(x0 + 3, x1 - 3), rng.uniform(y0 + 3, y1 - 3))
                _car(b, c, float(rng.choice([0.0, np.pi / 2])), 4.4, CAR_PALETTE[rng.integers(len(CAR_PALETTE))],
                     state["group"], z0=KERB_H_M)
                state["group"] += 1
            fence(b, rng, rect, street)
        else:  # a plaza: a monument, a kiosk and a few trees
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            b.add(g.cylinder((cx, cy), 3.0, 1.0, KERB_H_M, 16), g.FACADE, [0.7, 0.7, 0.72])
            b.add(g.cylinder((cx, cy), 0.6, rng.uniform(6, 14), KERB_H_M, 8), g.METAL, [0.35, 0.40, 0.38])
            for _ in range(6):
                tree(b, rng, (rng.uniform(x0 + 2, x1 - 2), rng.uniform(y0 + 2, y1 - 2)), big=True)
        # buildings at the far side of open areas so the view is not empty
        _frontage(b, rng, "detached", rect, street, state, only_back=True)
        return
    _frontage(b, rng, kind, rect, street, state)


def _frontage(b: MeshBuilder, rng, kind: str, rect, street, state, only_back: bool = False) -> None:
    """Buildings along each street-facing edge of a block, with varied width, height, setback and gaps."""
    x0, y0, x1, y1 = rect
    half = [(y1 - y0) / 2, (x1 - x0) / 2, (y1 - y0) / 2, (x1 - x0) / 2]
    edges = [((x0, y0), (1, 0), (0, 1), x1 - x0), ((x1, y0), (0, 1), (-1, 0), y1 - y0),
             ((x1, y1), (-1, 0), (0, -1), x1 - x0), ((x0, y1), (0, -1), (1, 0), y1 - y0)]
    for e, ((ox, oy), along, inward, length) in enumerate(edges):
        if not street[e] or (only_back and rng.random() < 0.6):
            continue
        along, inward = np.array(along, float), np.array(inward, float)
        s = rng.uniform(0.0, 4.0)
        while s < length - 5.0:
            if kind == "terrace":
                w, d, h = rng.uniform(7, 22), rng.uniform(10, 16), rng.uniform(9, 20)
                setback, gap = rng.uniform(0, 2.5), (rng.uniform(3, 14) if rng.random() < 0.3 else 0.0)
            elif kind == "detached":
                w, d, h = rng.uniform(8, 14), rng.uniform(8, 12), rng.uniform(5, 10)
                setback, gap = rng.uniform(3, 7), rng.uniform(4, 12)
            elif kind == "towers":
                w, d, h = rng.uniform(14, 30), rng.uniform(14, 24), rng.uniform(20, 42)
                setback, gap = rng.uniform(1, 6), rng.uniform(6, 20)
            else:  # mixed
                w, d, h = rng.uniform(8, 26), rng.uniform(8, 18), rng.uniform(5, 28)
                setback, gap = rng.uniform(0, 5), (rng.uniform(3, 15) if rng.random() < 0.5 else 0.0)
            w = min(w, length - s)
            d = min(d, max(4.0, half[e] - 1.0))
            if w < 4.0:
                break
            c = np.array([ox, oy]) + along * (s + w / 2) + inward * (setback + d / 2)
            yaw = float(np.arctan2(along[1], along[0]))
            _building(b, rng, c, w, d, h, yaw, kind, state)
            _front(b, rng, np.array([ox, oy]) + along * s, along, inward, w, setback, yaw)
            if gap > 0 and rng.random() < 0.6:
                gc = np.array([ox, oy]) + along * (s + w + gap / 2) + inward * rng.uniform(2, 5)
                tree(b, rng, gc, big=gap > 7)
            s += w + gap


def _building(b: MeshBuilder, rng, c, w: float, d: float, h: float, yaw: float, kind: str, state) -> None:
    grp = state["group"]
    state["group"] += 1
    colour = jit(rng, FACADE_PALETTE[rng.integers(len(FACADE_PALETTE))], 0.12)
    curtain = kind == "towers" and rng.random() < 0.5
    su = rng.uniform(2.2, 4.5) if not curtain else rng.uniform(1.4, 2.0)
    sv = rng.uniform(2.9, 3.8)
    wf = rng.uniform(0.35, 0.7) if not curtain else 0.92
    hf = rng.uniform(0.4, 0.62) if not curtain else 0.85
    shop = float(kind in ("terrace", "mixed") and rng.random() < 0.45)
    roof = jit(rng, [0.30, 0.22, 0.20] if rng.random() < 0.4 else [0.35, 0.35, 0.36], 0.1)
    tiers = [(w, d, h)]
    if h > 14 and rng.random() < 0.4:  # a set-back upper part
        tiers = [(w, d, h * rng.uniform(0.5, 0.75)), (w * rng.uniform(0.5, 0.8), d * rng.uniform(0.5, 0.8), h)]
    z0 = 0.0
    for tw, td, th in tiers:
        m = g.box(c, (tw, td, th - z0), yaw, z0)
        fn = np.asarray(m.face_normals)
        tri_c = np.asarray(m.triangles_center)
        vertical = np.abs(fn[:, 2]) < 0.5
        mat = np.where(vertical, g.FACADE, g.ROOF).astype(np.uint8)
        alb = np.where(vertical[:, None], colour, roof)
        tex = np.zeros((len(fn), g.TEX_FIELDS), np.float32)
        # wall origin: the box centre projected onto each wall plane, so windows are centred per wall
        dist = np.einsum("ij,ij->i", tri_c[:, :2] - np.asarray(c)[None], fn[:, :2])
        origin = np.asarray(c)[None] + fn[:, :2] * dist[:, None]
        tex[:, 0:2] = origin
        tex[:, 2] = -fn[:, 1]
        tex[:, 3] = fn[:, 0]
        tex[:, 4:8] = [su, sv, wf, hf]
        tex[:, 8] = shop if z0 == 0.0 else 0.0
        tex[:, 9] = th
        b.add(m, g.FACADE, colour, grp, tex, face_material=mat, face_albedo=alb)
        z0 = th


def _front(b: MeshBuilder, rng, start, along, inward, w: float, setback: float, yaw: float) -> None:
    """What stands in front of a facade at LiDAR height: a hedge or low wall, an awning, steps, bollards.

    The LiDAR sees only up to +2 deg, i.e. the lower few metres of the street: these features (and the
    setbacks and gaps) are what make places distinct in depth images, not the building heights.
    """
    r = rng.random()
    mid = start + along * (w / 2)
    if setback > 2.0 and r < 0.5:  # front garden: hedge or low wall with a gate gap
        gate = rng.uniform(0.25, 0.75) * w
        h = rng.uniform(0.6, 1.6)
        hedge = rng.random() < 0.6
        for a0, a1 in ((0.0, gate - 0.6), (gate + 0.6, w)):
            if a1 - a0 > 0.5:
                c = start + along * ((a0 + a1) / 2) + inward * 0.3
                b.add(g.box(c, (a1 - a0, 0.5 if hedge else 0.25, h), yaw, KERB_H_M),
                      g.FOLIAGE if hedge else g.FENCE,
                      jit(rng, [0.16, 0.30, 0.10] if hedge else [0.55, 0.50, 0.45], 0.15))
    elif setback < 1.5 and r < 0.35:  # shop awning over the sidewalk
        depth = rng.uniform(1.2, 2.2)
        c = mid + inward * (setback - depth / 2)
        b.add(g.box(c, (w * rng.uniform(0.5, 0.9), depth, 0.15), yaw, rng.uniform(2.4, 3.0)), g.SIGN,
              jit(rng, [[0.6, 0.1, 0.1], [0.1, 0.35, 0.2], [0.2, 0.2, 0.5], [0.8, 0.6, 0.2]][int(rng.integers(4))], 0.1))
    elif r < 0.55:  # steps to the door
        c = mid + inward * (setback - 0.6)
        b.add(g.box(c, (rng.uniform(1.5, 3.0), 1.2, rng.uniform(0.3, 0.7)), yaw, 0.0), g.PAVING, [0.6, 0.6, 0.58])
    elif r < 0.7:  # a row of bollards
        for k in range(int(rng.integers(3, 7))):
            c = start + along * (w * (k + 0.5) / 6) - inward * rng.uniform(0.0, 0.4)
            b.add(g.cylinder(c, 0.1, 0.9, KERB_H_M, 6), g.METAL, [0.25, 0.25, 0.27])


def _car(b: MeshBuilder, c, yaw: float, length: float, rgb, group: int, z0: float = 0.0) -> None:
    w = 1.8
    b.add(g.box(c, (length * 0.9, w * 0.9, 0.35), yaw, z0 + 0.05), g.CAR, [0.05, 0.05, 0.05], group)
    b.add(g.box(c, (length, w, 0.65), yaw, z0 + 0.35), g.CAR, rgb, group)
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    cab = np.asarray(c) - fwd * length * 0.05
    b.add(g.box(cab, (length * 0.55, w * 0.9, 0.55), yaw, z0 + 1.0), g.CAR_GLASS, [0.10, 0.12, 0.15], group)


def _parking_spots(rng, x_lines, y_lines) -> np.ndarray:
    """Spots in the parking strips of each street side between crossings (some streets have none)."""
    spots = []
    clear = ROAD_HALF_M + 6.0
    off = LANE_W_M + PARK_W_M / 2
    for axis, lines, others in ((0, x_lines, y_lines), (1, y_lines, x_lines)):
        for c in lines:
            for a, z in zip(others[:-1], others[1:]):
                for side in (-1, 1):
                    if rng.random() < 0.3:
                        continue
                    s = a + clear + rng.uniform(0, 4)
                    while s < z - clear:
                        length = rng.uniform(3.9, 4.9)
                        perm = float(rng.random() < 0.5)
                        col = float(rng.integers(len(CAR_PALETTE)))
                        if axis == 0:
                            spots.append((c + side * off, s + length / 2, np.pi / 2, perm, col, length))
                        else:
                            spots.append((s + length / 2, c + side * off, 0.0, perm, col, length))
                        s += length + rng.uniform(0.8, 3.0)
    return np.asarray(spots, np.float64).reshape(-1, 6)
