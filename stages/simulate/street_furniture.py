"""Street furniture of the procedural town: lamps, signs, benches, shelters, trees and fences on the sidewalks.

Each function adds meshes to a ``MeshBuilder`` and draws its randomness from the generator it is given, in
a fixed order, so a town's seed still decides every piece (:func:`stages.simulate.town.build_town`).
"""
from __future__ import annotations

import numpy as np

from stages.simulate import geometry as g
from stages.simulate.geometry import MeshBuilder

KERB_H_M = 0.12  # sidewalk height above the road: furniture stands on it


def jit(rng: np.random.Generator, rgb, amount: float) -> np.ndarray:
    """``rgb`` with each channel scaled by a random factor in ``1 +- amount`` (clipped to [0, 1])."""
    return np.clip(np.asarray(rgb, np.float32) * (1.0 + rng.uniform(-amount, amount, 3)), 0.0, 1.0)


def clutter(b: MeshBuilder, rng, p, along, inward, yaw: float) -> None:
    """One piece of sidewalk furniture: a bench, a bin, a kiosk, a bus shelter, a hydrant, a bike rack."""
    k = int(rng.integers(6))
    if k == 0:
        b.add(g.box(p + inward * 1.0, (1.8, 0.6, 0.45), yaw, KERB_H_M), g.FENCE, [0.45, 0.30, 0.18])
    elif k == 1:
        b.add(g.cylinder(p + inward * 0.5, 0.3, 1.0, KERB_H_M, 8), g.METAL, jit(rng, [0.2, 0.35, 0.2], 0.3))
    elif k == 2:
        b.add(g.box(p + inward * 1.6, (2.5, 2.0, 2.6), yaw, KERB_H_M), g.CAR, jit(rng, [0.5, 0.45, 0.3], 0.3))
    elif k == 3:  # bus shelter: roof and a back wall
        b.add(g.box(p + inward * 1.9, (4.0, 0.1, 2.3), yaw, KERB_H_M), g.CAR_GLASS, [0.3, 0.35, 0.38])
        b.add(g.box(p + inward * 1.3, (4.2, 1.4, 0.12), yaw, KERB_H_M + 2.3), g.METAL, [0.5, 0.5, 0.52])
    elif k == 4:
        b.add(g.cylinder(p + inward * 0.4, 0.15, 0.7, KERB_H_M, 8), g.SIGN, [0.8, 0.1, 0.1])
    else:
        for j in range(4):
            b.add(g.box(p + inward * 1.0 + along * (j * 0.7), (0.05, 0.6, 0.8), yaw, KERB_H_M), g.METAL, [0.6, 0.6, 0.6])


def tree(b: MeshBuilder, rng, c, big: bool = False) -> None:
    """A trunk and a blob crown at ground point ``c`` (``big``: park-sized)."""
    trunk_h = rng.uniform(2.0, 3.5) if not big else rng.uniform(2.5, 4.5)
    r = rng.uniform(1.4, 2.6) if not big else rng.uniform(2.2, 4.0)
    b.add(g.cylinder(c, rng.uniform(0.15, 0.3), trunk_h + r * 0.5, 0.0, 6), g.TRUNK, jit(rng, [0.30, 0.22, 0.15], 0.1))
    crown = g.blob((c[0], c[1], trunk_h + r * 0.8), (r, r, r * rng.uniform(0.8, 1.3)), rng)
    b.add(crown, g.FOLIAGE, jit(rng, [0.18, 0.34, 0.12], 0.25))


def fence(b: MeshBuilder, rng, rect, street) -> None:
    """A fence along the street sides (``street[e]`` True) of block ``rect`` = (x0, y0, x1, y1), with gaps."""
    x0, y0, x1, y1 = rect
    h = rng.uniform(0.8, 1.8)
    col = jit(rng, [0.25, 0.25, 0.27] if rng.random() < 0.5 else [0.55, 0.42, 0.30], 0.1)
    segs = [((x0 + x1) / 2, y0, x1 - x0, 0.08), (x1, (y0 + y1) / 2, 0.08, y1 - y0),
            ((x0 + x1) / 2, y1, x1 - x0, 0.08), (x0, (y0 + y1) / 2, 0.08, y1 - y0)]
    for e, (cx, cy, sx, sy) in enumerate(segs):
        if street[e] and rng.random() < 0.8:
            b.add(g.box((cx, cy), (sx, sy, h), 0.0, KERB_H_M), g.FENCE, col)


def sidewalk_furniture(b: MeshBuilder, rng, rect, street, kind: str) -> None:
    """Street lamps, signs and avenue trees on the sidewalk, near the kerb, spaced per street side."""
    x0, y0, x1, y1 = rect
    edges = [((x0, y0), (1, 0), (0, 1), x1 - x0), ((x1, y0), (0, 1), (-1, 0), y1 - y0),
             ((x1, y1), (-1, 0), (0, -1), x1 - x0), ((x0, y1), (0, -1), (1, 0), y1 - y0)]
    for e, ((ox, oy), along, inward, length) in enumerate(edges):
        if not street[e]:
            continue
        along, inward = np.array(along, float), np.array(inward, float)
        o = np.array([ox, oy])
        spacing = rng.uniform(22, 40)
        s = rng.uniform(3, spacing)
        while s < length - 3:
            p = o + along * s + inward * 0.6
            lamp(b, rng, p, -inward)
            s += spacing * rng.uniform(0.8, 1.2)
        s = rng.uniform(5, 30)
        while s < length - 5:  # street furniture, irregularly spaced
            clutter(b, rng, o + along * s, along, inward, float(np.arctan2(along[1], along[0])))
            s += rng.uniform(12, 45)
        if rng.random() < (0.55 if kind != "park" else 0.3):  # trees along this side, with irregular gaps
            s = rng.uniform(4, 10)
            step = rng.uniform(8, 16)
            while s < length - 4:
                if rng.random() < 0.8:
                    tree(b, rng, o + along * s + inward * 1.6)
                s += step * rng.uniform(0.7, 1.4)
        for end in (2.0, length - 2.0):  # signs near crossings, on some corners
            if rng.random() < 0.35:
                p = o + along * end + inward * 0.5
                b.add(g.cylinder(p, 0.04, 2.6, KERB_H_M, 6), g.METAL, [0.6, 0.6, 0.62])
                yaw = float(np.arctan2(along[1], along[0]))
                col = [[0.75, 0.1, 0.1], [0.1, 0.25, 0.7], [0.9, 0.8, 0.1]][int(rng.integers(3))]
                b.add(g.box(p, (0.7, 0.05, 0.7), yaw, 2.1), g.SIGN, col)


def lamp(b: MeshBuilder, rng, p, toward_road) -> None:
    """A 6.5 m street lamp at ``p`` whose arm reaches over the road (``toward_road``: unit 2-D direction)."""
    h = 6.5
    col = [0.32, 0.33, 0.35]
    b.add(g.cylinder(p, 0.09, h, KERB_H_M, 6), g.METAL, col)
    arm_c = p + toward_road * 0.9
    yaw = float(np.arctan2(toward_road[1], toward_road[0]))
    b.add(g.box(arm_c, (1.8, 0.12, 0.12), yaw, KERB_H_M + h - 0.2), g.METAL, col)
    b.add(g.box(p + toward_road * 1.7, (0.6, 0.3, 0.18), yaw, KERB_H_M + h - 0.35), g.METAL, [0.8, 0.8, 0.7])
