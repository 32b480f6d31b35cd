"""Surface appearance at hit points (procedural facade windows, doors, paving) and per-drive lighting.

Textures are functions of the hit point, evaluated for a whole ray batch at once: a facade's windows come
from the hit's (u, v) on its wall (u along the wall from the wall's centre, v = height), so geometry
stays simple boxes while the camera sees windows, shop fronts and doors. The LiDAR uses the same glass
mask (glass returns weakly, as on real drives).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.simulate import geometry as g


def _hash2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A cheap deterministic hash of integer cells to [0, 1)."""
    h = (a.astype(np.int64) * 73856093) ^ (b.astype(np.int64) * 19349663)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65536.0


# per-material ground texture: which materials, cell size (m), brightness noise, slab joints
_GROUND = np.zeros(len(g.REFLECTIVITY), bool)
_GROUND[[g.ASPHALT, g.SIDEWALK, g.PAVING, g.GRASS]] = True
_INV_CELL = np.ones(len(g.REFLECTIVITY), np.float32)
_INV_CELL[[g.ASPHALT, g.SIDEWALK, g.PAVING, g.GRASS]] = [1 / 1.5, 1 / 0.6, 1 / 0.4, 1 / 1.5]
_AMP = np.zeros(len(g.REFLECTIVITY), np.float32)
_AMP[[g.ASPHALT, g.SIDEWALK, g.PAVING, g.GRASS]] = [0.12, 0.18, 0.18, 0.35]
_JOINTS = np.zeros(len(g.REFLECTIVITY), bool)
_JOINTS[[g.SIDEWALK, g.PAVING]] = True


def facade_pattern(tex: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Window / door / floor-line / lit-window masks at facade hit ``points`` with texture rows ``tex``."""
    p = points
    u = (p[:, 0] - tex[:, 0]) * tex[:, 2] + (p[:, 1] - tex[:, 1]) * tex[:, 3]
    v = p[:, 2]
    su, sv, wf, hf, shop, top = (np.maximum(tex[:, k], 1e-3) if k < 6 else tex[:, k] for k in range(4, 10))
    fu = np.mod(u / su + 0.5, 1.0)  # window centred on each period, the wall centre on a window column
    fv = np.mod(v / sv, 1.0)
    upper = (v > sv) & (v < top - 0.6) & (tex[:, 4] > 0)
    win = upper & (np.abs(fu - 0.5) < wf / 2) & (fv > 0.28) & (fv < 0.28 + hf)
    # shop fronts: wide ground-floor windows; otherwise a door at the wall centre
    shopwin = (shop > 0) & (v > 0.5) & (v < sv * 0.8) & (np.abs(np.mod(u / 5.0, 1.0) - 0.5) < 0.42)
    door = (np.abs(u) < 0.65) & (v < 2.2) & ~shopwin & (tex[:, 4] > 0)
    band = upper & (np.abs(fv - 0.02) < 0.03)  # floor slab line
    lit = _hash2(np.floor(u / su), np.floor(v / sv)) < 0.12  # a few windows with lights/curtains
    return win | shopwin, door, band, lit


def surface(parts: g.MeshParts, tri: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Albedo (N, 3) float32 and glass mask (N,) at hit ``points`` of triangles ``tri`` (all hits)."""
    mat = parts.material[tri]
    albedo = parts.albedo[tri]
    glass = mat == g.CAR_GLASS
    fac = np.flatnonzero(mat == g.FACADE)
    if len(fac):
        win, door, band, lit = facade_pattern(parts.tex[tri[fac]], points[fac])
        a = albedo[fac]
        a[band] *= 0.8
        glass_rgb = np.where(lit[:, None], [0.55, 0.50, 0.35], [0.07, 0.09, 0.12]).astype(np.float32)
        a[win] = glass_rgb[win]
        a[door] = [0.25, 0.16, 0.10]
        albedo[fac] = a
        glass[fac] = win
    ground = np.flatnonzero(_GROUND[mat])
    if len(ground):
        p = points[ground]
        m = mat[ground]
        inv_cell = _INV_CELL[m]
        cx, cy = p[:, 0] * inv_cell, p[:, 1] * inv_cell
        fx, fy = np.floor(cx), np.floor(cy)
        shade = 1.0 + _AMP[m] * (_hash2(fx, fy) - 0.5)
        # joints between sidewalk slabs / paving stones
        joint = _JOINTS[m] & (((cx - fx) < 0.05) | ((cy - fy) < 0.05))
        shade[joint] *= 0.7
        albedo[ground] *= shade[:, None]
    return albedo, glass


@dataclass
class Lighting:
    """One drive's light and camera response (time of day, sky, exposure, colour jitter, noise)."""

    sun_dir: np.ndarray  # (3,) unit vector towards the sun, world frame
    sun_rgb: np.ndarray  # (3,)
    ambient_rgb: np.ndarray  # (3,) sky light
    sky_zenith: np.ndarray  # (3,)
    sky_horizon: np.ndarray  # (3,)
    exposure: float
    white_balance: np.ndarray  # (3,) per-channel gain
    haze_m: float  # distance at which a surface is 63 % sky-coloured
    noise_sigma: float  # sensor noise, in 8-bit counts
    group_gain: np.ndarray  # (G, 3) per-object albedo jitter (repaint, dirt, season)


def lighting_for_drive(town_seed: int, drive: int, n_groups: int) -> Lighting:
    """Time of day, sky, exposure and colour jitter of ``drive`` (seeded; drive 0 is a clear midday)."""
    rng = np.random.default_rng([town_seed, 7201, drive])
    if drive == 0:
        elev, azim, overcast = np.radians(52.0), np.radians(140.0), 0.0
    elif drive == 1:
        elev, azim, overcast = np.radians(24.0), np.radians(250.0), 0.25
    else:
        elev, azim, overcast = np.radians(rng.uniform(12, 62)), rng.uniform(0, 2 * np.pi), float(rng.uniform(0, 0.8))
    sun_dir = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    warm = np.clip((0.6 - elev) / 0.5, 0.0, 1.0)  # low sun is warmer
    sun_rgb = (1.0 - 0.75 * overcast) * np.array([1.0, 0.96 - 0.12 * warm, 0.90 - 0.3 * warm]) * 2.6
    ambient = (0.35 + 0.5 * overcast) * np.array([0.75, 0.85, 1.0])
    zenith = (1 - overcast) * np.array([0.25, 0.45, 0.85]) + overcast * np.array([0.62, 0.64, 0.68])
    horizon = (1 - overcast) * np.array([0.72, 0.80, 0.92]) + overcast * np.array([0.80, 0.80, 0.82])
    horizon = horizon + warm * np.array([0.15, 0.05, -0.1])
    gain = (1.0 + rng.uniform(-0.07, 0.07, (max(n_groups, 1), 3))).astype(np.float32)
    return Lighting(sun_dir=sun_dir, sun_rgb=sun_rgb, ambient_rgb=ambient, sky_zenith=zenith, sky_horizon=horizon,
                    exposure=float(rng.uniform(0.85, 1.15)), white_balance=1.0 + rng.uniform(-0.05, 0.05, 3),
                    haze_m=float(rng.uniform(450, 900)), noise_sigma=float(rng.uniform(1.5, 3.0)), group_gain=gain)
