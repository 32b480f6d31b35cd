"""Georeferencing: exact WGS84 <-> ENU, the yaw + translation fit to a GNSS track, map manifests."""
from __future__ import annotations

import numpy as np
import pytest

from stages.index.georef import Georef, enu_to_geodetic, fit_georef, geodetic_to_enu, map_georef

ORIGIN = (49.011, 8.416, 115.0)


def test_enu_round_trip_is_exact_to_a_millimetre():
    rng = np.random.default_rng(0)
    enu = rng.uniform(-20_000, 20_000, (200, 3)) * np.array([1, 1, 0.01])
    lat, lon, alt = enu_to_geodetic(enu, ORIGIN)
    back = geodetic_to_enu(lat, lon, alt, ORIGIN)
    assert np.abs(back - enu).max() < 1e-3
    # 1 km north is ~0.009 deg of latitude at 49 deg (meridian radius ~6.37e6 m)
    lat1, _, _ = enu_to_geodetic(np.array([[0.0, 1000.0, 0.0]]), ORIGIN)
    assert abs((lat1[0] - ORIGIN[0]) * np.pi / 180 * 6.3726e6 - 1000.0) < 1.0


def _track(yaw_deg: float, t, noise_m: float, n: int = 300, seed: int = 0):
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 2 * np.pi, n)
    xyz = np.stack([400 * np.cos(s), 250 * np.sin(2 * s), np.zeros(n)], 1)
    c, si = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    R = np.array([[c, -si, 0], [si, c, 0], [0, 0, 1]])
    enu = xyz @ R.T + np.asarray(t) + rng.normal(0, noise_m, (n, 3)) * np.array([1, 1, 0])
    lat, lon, alt = enu_to_geodetic(enu, ORIGIN)
    return lat, lon, alt, xyz


@pytest.mark.parametrize("yaw", [0.0, 37.0, -150.0])
def test_fit_recovers_yaw_and_offset_and_reports_the_noise(yaw):
    lat, lon, alt, xyz = _track(yaw, [120.0, -40.0, 3.0], noise_m=1.0)
    g, why = fit_georef(lat, lon, alt, xyz, origin=ORIGIN)
    assert why == "" and g is not None
    assert abs(((g.yaw_deg - yaw) + 180) % 360 - 180) < 0.2
    np.testing.assert_allclose(g.t_enu_map_m[:2], [120.0, -40.0], atol=0.3)
    assert 1.1 < g.rms_m < 1.6  # 2-D noise of 1 m per axis: RMS ~1.41 m
    back = g.map_from_geodetic(lat, lon, alt)
    assert np.median(np.linalg.norm(back[:, :2] - xyz[:, :2], axis=1)) < 1.6


def test_fit_leaves_multipath_out():
    lat, lon, alt, xyz = _track(10.0, [0, 0, 0], noise_m=0.5)
    enu = geodetic_to_enu(lat, lon, alt, ORIGIN)
    enu[100:110, 0] += 40.0  # a 40 m multipath excursion
    lat, lon, alt = enu_to_geodetic(enu, ORIGIN)
    g, _ = fit_georef(lat, lon, alt, xyz, origin=ORIGIN)
    assert g.outliers >= 10 and g.rms_m < 1.0


def test_short_track_is_refused_with_a_reason():
    lat, lon, alt, xyz = _track(0.0, [0, 0, 0], 0.1, n=5)
    g, why = fit_georef(lat, lon, alt, xyz[:, :] * 0.01)
    assert g is None and "spans" in why


def test_map_georef_needs_every_drive_to_have_gnss():
    lat, lon, alt, xyz = _track(5.0, [1, 2, 0], 0.5)
    track = {"lat_deg": lat.tolist(), "lon_deg": lon.tolist(), "alt_m": alt.tolist(),
             "x": xyz[:, 0].tolist(), "y": xyz[:, 1].tolist(), "z": xyz[:, 2].tolist()}
    ok = map_georef({"d0": {"gnss_track": track}})
    assert ok["georeferenced"] and Georef.from_dict(ok).fixes == 300
    missing = map_georef({"d0": {"gnss_track": track}, "d1": {}})
    assert missing == {"georeferenced": False,
                       "reason": "drive d1 has no GNSS track (no NavSatFix / OXTS when it was ingested)"}
    assert Georef.from_dict(missing) is None and Georef.from_dict({}) is None
