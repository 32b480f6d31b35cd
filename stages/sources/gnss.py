"""GNSS fixes of a drive (sensor_msgs/NavSatFix in MCAP / bags, KITTI OXTS), cleaned for use as a prior.

Bad fixes never stop a read: a fix without a fix status, with NaN coordinates, or with coordinates
that are not WGS84 degrees (a projected or other datum written into latitude/longitude) is dropped;
a fix whose covariance is unknown, NaN or zero keeps its position with an unknown sigma (NaN: the
prior then uses its configured radius). Everything dropped or doubted is counted in one warning line.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.poses.interpolate import sorted_unique_stamps

# OXTS record columns (KITTI raw devkit dataformat.txt)
OXTS_POS_ACCURACY = 23  # position accuracy, north/east, metres
OXTS_NAVSTAT = 25


@dataclass
class GnssFixes:
    """Valid fixes of one GNSS source, in time order (WGS84)."""

    stamps_ns: np.ndarray  # (N,) int64, strictly increasing
    lat_deg: np.ndarray  # (N,) float64
    lon_deg: np.ndarray
    alt_m: np.ndarray
    sigma_m: np.ndarray  # (N,) horizontal 1-sigma from the covariance; NaN where the source gives none
    source: str  # topic or file
    dropped: dict[str, int]  # reason -> count of fixes not kept or doubted

    def __len__(self) -> int:
        return int(len(self.stamps_ns))

    def warning(self) -> str | None:
        """One line naming what was dropped or doubted, or None when every fix was clean."""
        if not self.dropped:
            return None
        parts = ", ".join(f"{n} {why}" for why, n in sorted(self.dropped.items()))
        return f"{self.source}: GNSS fixes not used as given: {parts}"


def sigma_from_covariance(cov, cov_type: int) -> float:
    """Horizontal 1-sigma (m) of a NavSatFix covariance (row-major 3x3 ENU), NaN when unknown or unusable."""
    try:
        c = np.asarray(cov, np.float64).reshape(-1)
    except (TypeError, ValueError):
        return float("nan")
    if int(cov_type) <= 0 or c.size < 5 or not np.isfinite(c[[0, 4]]).all() or c[0] <= 0 or c[4] <= 0:
        return float("nan")
    return float(np.sqrt(0.5 * (c[0] + c[4])))


def clean_fixes(stamps_ns, lat, lon, alt, sigma, status_ok, source: str) -> GnssFixes:
    """Drop unusable fixes (counted by reason), sort by stamp, drop duplicate stamps."""
    st = np.asarray(stamps_ns, np.int64)
    lat, lon, alt, sigma = (np.asarray(v, np.float64) for v in (lat, lon, alt, sigma))
    status_ok = np.asarray(status_ok, bool)
    dropped: dict[str, int] = {}

    def count(mask: np.ndarray, why: str) -> None:
        if mask.any():
            dropped[why] = dropped.get(why, 0) + int(mask.sum())

    finite = np.isfinite(lat) & np.isfinite(lon)
    wgs84 = finite & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0) & ~((lat == 0) & (lon == 0))
    count(~status_ok, "with status 'no fix'")
    count(status_ok & ~finite, "with NaN coordinates")
    count(status_ok & finite & ~wgs84, "not in WGS84 degrees (another datum or projected coordinates?)")
    keep = status_ok & wgs84
    count(keep & ~(np.isfinite(sigma) & (sigma > 0)), "kept with an unknown, NaN or zero covariance")
    alt = np.where(np.isfinite(alt), alt, 0.0)
    order = sorted_unique_stamps(st[keep])
    duplicate = np.ones(int(keep.sum()), bool)
    duplicate[order] = False
    count(duplicate, "with a duplicate stamp")
    st, lat, lon, alt, sigma = (v[keep][order] for v in (st, lat, lon, alt, sigma))
    return GnssFixes(st, lat, lon, alt, sigma, source, dropped)


def navsat_fixes(msgs: list[tuple[int, object]], topic: str) -> GnssFixes:
    """(stamp_ns, decoded NavSatFix) pairs -> cleaned fixes."""
    n = len(msgs)
    st, lat, lon, alt, sig = (np.empty(n, np.int64), np.empty(n), np.empty(n), np.empty(n), np.empty(n))
    ok = np.zeros(n, bool)
    for i, (s, m) in enumerate(msgs):
        st[i] = s
        lat[i], lon[i], alt[i] = float(m.latitude), float(m.longitude), float(m.altitude)
        ok[i] = int(m.status.status) >= 0
        sig[i] = sigma_from_covariance(getattr(m, "position_covariance", ()), getattr(m, "position_covariance_type", 0))
    return clean_fixes(st, lat, lon, alt, sig, ok, topic)


def oxts_fixes(stamps_ns: np.ndarray, rows: list[list[float]], source: str = "oxts") -> GnssFixes:
    """KITTI OXTS records -> cleaned fixes (sigma: the record's position accuracy when it has one)."""
    n = len(rows)
    lat = np.asarray([r[0] for r in rows], np.float64) if n else np.zeros(0)
    lon = np.asarray([r[1] for r in rows], np.float64) if n else np.zeros(0)
    alt = np.asarray([r[2] for r in rows], np.float64) if n else np.zeros(0)
    sig = np.asarray([r[OXTS_POS_ACCURACY] if len(r) > OXTS_POS_ACCURACY else np.nan for r in rows], np.float64)
    return clean_fixes(stamps_ns, lat, lon, alt, sig, np.ones(n, bool), source)


def fixes_at(fixes: GnssFixes, stamps_ns: np.ndarray, max_gap_ns: int = 2_000_000_000):
    """(lat, lon, alt, sigma, ok) at ``stamps_ns``: linear interpolation between fixes; ok False where
    the nearest fix is further than ``max_gap_ns`` away (no fix in a tunnel is no prior, not an old one)."""
    q = np.asarray(stamps_ns, np.int64)
    if len(fixes) == 0:
        nan = np.full(len(q), np.nan)
        return nan, nan, nan, nan, np.zeros(len(q), bool)
    t = fixes.stamps_ns.astype(np.float64)
    qf = q.astype(np.float64)
    out = [np.interp(qf, t, v) for v in (fixes.lat_deg, fixes.lon_deg, fixes.alt_m)]
    hi = np.clip(np.searchsorted(fixes.stamps_ns, q), 0, len(t) - 1)
    lo = np.clip(hi - 1, 0, len(t) - 1)
    d_lo, d_hi = np.abs(q - fixes.stamps_ns[lo]), np.abs(q - fixes.stamps_ns[hi])
    nearest = np.where(d_lo <= d_hi, lo, hi)
    return out[0], out[1], out[2], fixes.sigma_m[nearest], np.minimum(d_lo, d_hi) <= max_gap_ns
