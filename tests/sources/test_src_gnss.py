"""The GNSS prior's fixes: NavSatFix in MCAP and ROS 1 bags beside an odometry pose source, KITTI OXTS,
and bad fixes (no fix, NaN, zero covariance, not WGS84 degrees) counted in one warning line."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fixtures_logs import T0_NS, _header, drive_messages, index_log, store_for, write_messages_mcap, write_messages_ros1

KITTI = Path("/work/shared/data/kitti-raw-0013/2011_09_26/2011_09_26_drive_0013_sync")


def fix_msg(store, ros1: bool, stamp_ns: int, lat: float, lon: float, sigma_m: float | None, status: int = 0):
    g = store.types
    cov = np.zeros(9) if sigma_m is None else np.diag([sigma_m**2, sigma_m**2, 4 * sigma_m**2]).reshape(-1)
    return g["sensor_msgs/msg/NavSatFix"](
        header=_header(store, ros1, stamp_ns, "gps"), status=g["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
        latitude=lat, longitude=lon, altitude=110.0, position_covariance=cov,
        position_covariance_type=0 if sigma_m is None else 2)


def messages_with_fixes(ros1: bool):
    store = store_for(ros1)
    msgs = drive_messages(ros1=ros1, n_frames=10)
    bad = {3: dict(status=-1), 5: dict(lat=float("nan")), 7: dict(sigma_m=None), 9: dict(lat=5_432_100.0)}
    for j in range(12):
        s = T0_NS + j * 100_000_000
        kw = dict(lat=49.0 + 1e-5 * j, lon=8.4, sigma_m=2.0)
        kw.update(bad.get(j, {}))
        msgs.append(("/gps/fix", "sensor_msgs/msg/NavSatFix", s + 7, fix_msg(store, ros1, s, **kw)))
    msgs.sort(key=lambda m: m[2])
    return msgs



def test_navsatfix_beside_odometry_in_mcap(tmp_path):
    idx = index_log(write_messages_mcap(tmp_path / "d.mcap", messages_with_fixes(False)))
    assert len(idx.gnss) == 9 and idx.gnss.dropped["with status 'no fix'"] == 1
    np.testing.assert_allclose(idx.gnss.lat_deg[:3], [49.0, 49.00001, 49.00002])
    assert np.count_nonzero(np.isnan(idx.gnss.sigma_m)) == 1 and np.nanmax(idx.gnss.sigma_m) == pytest.approx(2.0)
    assert [w for w in idx.warnings if "GNSS" in w] == [
        "/gps/fix: GNSS fixes not used as given: 1 kept with an unknown, NaN or zero covariance, "
        "1 not in WGS84 degrees (another datum or projected coordinates?), 1 with NaN coordinates, 1 with status 'no fix'"]


def test_navsatfix_in_a_ros1_bag(tmp_path):
    idx = index_log(write_messages_ros1(tmp_path / "d.bag", messages_with_fixes(True)))
    assert idx.pose_source == "/odom" and len(idx.gnss) == 9
    assert sum(idx.gnss.dropped.values()) == 4


def test_log_without_gnss_has_none(tmp_path):
    idx = index_log(write_messages_mcap(tmp_path / "d.mcap", drive_messages(n_frames=4)))
    assert idx.gnss is None


@pytest.mark.skipif(not KITTI.is_dir(), reason="KITTI raw drive 0013 not present in /work/shared/data")
def test_kitti_oxts_fixes_and_their_accuracy():
    from stages.sources.open import open_log

    log = open_log(KITTI)
    try:
        idx = log.index(None, need_lidar=False)
    finally:
        log.close()
    g = idx.gnss
    assert g.source == "oxts" and len(g) == len(idx.poses.stamps_ns)
    assert 49.0 < g.lat_deg.min() < g.lat_deg.max() < 49.1 and 8.4 < g.lon_deg.min() < 8.5
    assert 0.0 < np.median(g.sigma_m) < 1.0  # OXTS pos_accuracy: RTK-grade, decimetres


@pytest.mark.skipif(not KITTI.is_dir(), reason="KITTI raw drive 0013 not present in /work/shared/data")
def test_kitti_track_georeferences_its_own_poses_and_the_prior_lands_on_them():
    from stages.index.georef import Georef, map_georef
    from stages.ingest.gnss_track import gnss_track
    from stages.localize.prior import PriorParams, query_prior
    from stages.sources.open import open_log

    log = open_log(KITTI)
    try:
        idx = log.index(None, need_lidar=False)
    finally:
        log.close()
    track = gnss_track(idx, step_m=5.0)
    assert track["source"] == "oxts" and track["world_frame"] == "kitti_oxts_first"
    assert 15 <= len(track["x"]) <= len(idx.gnss)  # thinned to one fix per 5 m of travel
    geo = map_georef({"kitti": {"gnss_track": track}})
    g = Georef.from_dict(geo)
    assert g.rms_m < 0.1  # OXTS poses are the fixes themselves (Mercator vs ENU differ by centimetres)

    class _Map:  # what query_prior reads of a map: positions
        positions = idx.poses.T_world_body[:, :3, 3]

    prior = query_prior(idx.gnss, idx.poses.stamps_ns, g, _Map.positions, PriorParams(), "kitti", "kitti")
    assert prior.usable.all() and prior.warnings == []
    np.testing.assert_allclose(prior.xyz[:, :2], _Map.positions[:, :2], atol=0.15)
    assert np.all(prior.radius_m == 50.0)  # RTK-grade sigma: the configured radius
