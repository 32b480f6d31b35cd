"""Georeferencing: how a map's world frame sits on the Earth (WGS84).

A map frame (an odometry ``map`` frame, KITTI's first-OXTS frame) is a local metric frame with z up.
Its relation to WGS84 is a local East-North-Up (ENU) frame about an origin fix, and a rigid transform
``T_enu_map`` fitted to the mapping drives' GNSS track against their poses: a rotation about the up
axis plus a translation. Roll and pitch are not fitted: the frames are gravity-aligned, and a nearly
planar track with noisy GNSS altitude cannot tell them apart from noise. The fit's RMS horizontal
residual says how well the map knows where it is (GNSS noise plus any drift of the map's poses).

Everything here is pure: arrays in, arrays out.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3
DATUM = "WGS84"


def geodetic_to_ecef(lat_deg, lon_deg, alt_m) -> np.ndarray:
    """WGS84 latitude/longitude (deg) and ellipsoidal altitude (m) -> (N, 3) ECEF metres."""
    lat, lon = np.radians(np.asarray(lat_deg, np.float64)), np.radians(np.asarray(lon_deg, np.float64))
    alt = np.asarray(alt_m, np.float64)
    n = WGS84_A_M / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([(n + alt) * np.cos(lat) * np.cos(lon), (n + alt) * np.cos(lat) * np.sin(lon),
                     (n * (1 - WGS84_E2) + alt) * np.sin(lat)], axis=-1)


def _R_enu_ecef(lat0_deg: float, lon0_deg: float) -> np.ndarray:
    la, lo = math.radians(lat0_deg), math.radians(lon0_deg)
    return np.array([[-math.sin(lo), math.cos(lo), 0.0],
                     [-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)],
                     [math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)]])


def geodetic_to_enu(lat_deg, lon_deg, alt_m, origin: tuple[float, float, float]) -> np.ndarray:
    """Fixes -> (N, 3) East-North-Up metres about ``origin`` = (lat_deg, lon_deg, alt_m)."""
    ecef = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
    ecef0 = geodetic_to_ecef(origin[0], origin[1], origin[2])
    return (ecef - ecef0) @ _R_enu_ecef(origin[0], origin[1]).T


def enu_to_geodetic(enu: np.ndarray, origin: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) ENU metres about ``origin`` -> (lat_deg, lon_deg, alt_m), exact to < 1 mm (Bowring, 2 iterations)."""
    enu = np.atleast_2d(np.asarray(enu, np.float64))
    ecef = enu @ _R_enu_ecef(origin[0], origin[1]) + geodetic_to_ecef(origin[0], origin[1], origin[2])
    x, y, z = ecef[:, 0], ecef[:, 1], ecef[:, 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1 - WGS84_E2))
    for _ in range(4):
        n = WGS84_A_M / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
        alt = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1 - WGS84_E2 * n / (n + alt)))
    n = WGS84_A_M / np.sqrt(1 - WGS84_E2 * np.sin(lat) ** 2)
    alt = p / np.cos(lat) - n
    return np.degrees(lat), np.degrees(lon), alt


@dataclass
class Georef:
    """A map frame on the Earth: ``p_enu = R(yaw) p_map + t`` about the ENU origin."""

    origin_lat_deg: float
    origin_lon_deg: float
    origin_alt_m: float
    yaw_deg: float  # rotation of the map frame about up, counter-clockwise from East
    t_enu_map_m: list[float]  # (3,) translation
    rms_m: float  # RMS horizontal residual of the fit
    max_m: float  # largest horizontal residual kept
    fixes: int  # fixes the fit used
    outliers: int = 0  # fixes left out of the fit (residual far above the rest)
    drives: list[str] = field(default_factory=list)
    datum: str = DATUM

    @property
    def origin(self) -> tuple[float, float, float]:
        return (self.origin_lat_deg, self.origin_lon_deg, self.origin_alt_m)

    def R(self) -> np.ndarray:
        """(3, 3) rotation map -> ENU."""
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def map_from_geodetic(self, lat_deg, lon_deg, alt_m) -> np.ndarray:
        """WGS84 fixes -> (N, 3) positions in the map frame."""
        enu = geodetic_to_enu(lat_deg, lon_deg, alt_m, self.origin)
        return (enu - np.asarray(self.t_enu_map_m)) @ self.R()  # R^T (p - t), row-wise

    def geodetic_from_map(self, xyz_map: np.ndarray):
        """(N, 3) map positions -> (lat_deg, lon_deg, alt_m)."""
        enu = np.atleast_2d(xyz_map) @ self.R().T + np.asarray(self.t_enu_map_m)
        return enu_to_geodetic(enu, self.origin)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the manifest's ``georef``), ``georeferenced: true``."""
        return {"georeferenced": True, **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "Georef | None":
        """The manifest's ``georef`` -> Georef, or None when the map is not georeferenced."""
        if not isinstance(data, dict) or not data.get("georeferenced"):
            return None
        known = set(cls.__dataclass_fields__)
        try:
            return cls(**{k: v for k, v in data.items() if k in known})
        except TypeError:
            return None


def fit_yaw_translation(xyz_map: np.ndarray, enu: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares yaw (deg) and translation with ``enu ~ R(yaw) xyz_map + t`` (2-D Kabsch; z: mean offset)."""
    a, b = np.asarray(xyz_map, np.float64), np.asarray(enu, np.float64)
    ca, cb = a[:, :2].mean(0), b[:, :2].mean(0)
    H = (a[:, :2] - ca).T @ (b[:, :2] - cb)
    yaw = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    c, s = math.cos(yaw), math.sin(yaw)
    R2 = np.array([[c, -s], [s, c]])
    t = np.empty(3)
    t[:2] = cb - R2 @ ca
    t[2] = float(np.mean(b[:, 2] - a[:, 2]))
    return math.degrees(yaw), t


def fit_georef(lat_deg, lon_deg, alt_m, xyz_map, drives: list[str] | None = None,
               origin: tuple[float, float, float] | None = None, min_fixes: int = 3,
               min_extent_m: float = 20.0) -> tuple[Georef | None, str]:
    """Fit ``T_enu_map`` to paired fixes and map positions; returns (georef, '') or (None, why not).

    Fixes with a residual above ``max(3 * median, 5 m)`` (multipath) are left out and the fit repeated once.
    A track shorter than ``min_extent_m`` cannot fix the yaw and is refused.
    """
    lat, lon, alt = (np.asarray(v, np.float64) for v in (lat_deg, lon_deg, alt_m))
    xyz = np.asarray(xyz_map, np.float64).reshape(-1, 3)
    ok = np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt) & np.isfinite(xyz).all(1)
    lat, lon, alt, xyz = lat[ok], lon[ok], alt[ok], xyz[ok]
    if len(lat) < min_fixes:
        return None, f"{len(lat)} usable GNSS fix(es) paired with poses; at least {min_fixes} are needed"
    extent = float(np.ptp(xyz[:, :2], axis=0).max())
    if extent < min_extent_m:
        return None, f"the GNSS track spans {extent:.1f} m; at least {min_extent_m:g} m are needed to fix the heading"
    origin = origin or (float(lat[0]), float(lon[0]), float(alt[0]))
    enu = geodetic_to_enu(lat, lon, alt, origin)
    keep = np.ones(len(enu), bool)
    for _ in range(3):
        g = _fitted(origin, xyz[keep], enu[keep])
        res = np.linalg.norm((xyz @ g.R().T + np.asarray(g.t_enu_map_m))[:, :2] - enu[:, :2], axis=1)
        new_keep = res <= max(3.0 * float(np.median(res)), 5.0)
        if new_keep.sum() < min_fixes or (new_keep == keep).all():
            break
        keep = new_keep
    g = _fitted(origin, xyz[keep], enu[keep])
    res = np.linalg.norm((xyz @ g.R().T + np.asarray(g.t_enu_map_m))[:, :2] - enu[:, :2], axis=1)
    g.rms_m = float(np.sqrt(np.mean(res[keep] ** 2)))
    g.max_m = float(res[keep].max())
    g.fixes, g.outliers, g.drives = int(keep.sum()), int((~keep).sum()), list(drives or [])
    return g, ""


def _fitted(origin, xyz: np.ndarray, enu: np.ndarray) -> Georef:
    yaw, t = fit_yaw_translation(xyz, enu)
    return Georef(*origin, yaw_deg=yaw, t_enu_map_m=t.tolist(), rms_m=0.0, max_m=0.0, fixes=0)


def map_georef(shard_manifests: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The map manifest's ``georef`` from its drives' shard-set manifests (their ``gnss_track``).

    Every mapping drive must have a GNSS track: a map that knows only part of its frame's place would
    gate some queries with a fit that other drives' poses never entered.
    """
    from stages.ingest.gnss_track import track_arrays

    parts = []
    for drive in sorted(shard_manifests):
        track = (shard_manifests[drive] or {}).get("gnss_track")
        lat, lon, alt, xyz = track_arrays(track) if isinstance(track, dict) else track_arrays({})
        if len(lat) == 0:
            return {"georeferenced": False, "reason": f"drive {drive} has no GNSS track (no NavSatFix / OXTS when it was ingested)"}
        parts.append((lat, lon, alt, xyz))
    if not parts:
        return {"georeferenced": False, "reason": "no drives"}
    lat, lon, alt, xyz = (np.concatenate([p[i] for p in parts]) for i in range(4))
    geo, why = fit_georef(lat, lon, alt, xyz, drives=sorted(shard_manifests))
    return geo.to_dict() if geo is not None else {"georeferenced": False, "reason": why}
