"""localize --prior gnss end to end: a georeferenced map whose street repeats itself (each place twice,
50 m apart), a camera-only query MCAP with /gps/fix; the prior picks the right copy, --prior none and a
log without GNSS give today's results, and the refusals / warnings."""
from __future__ import annotations

import json

import numpy as np
import pytest

from schemas.versioning import seal
from stages.index.georef import enu_to_geodetic
from stages.localize.poses_io import read_poses
from tests.fixtures_logs import (CAMERA_INFO_TOPIC, CAMERA_TOPIC, ODOM_TOPIC, T0_NS, T_BASE_CAM, _header, camera_info_msg,
                                 image_msg, odometry_msg, store_for, tf_msg, transform_stamped, write_messages_mcap)
from tests.index.map_fixtures import H, K_TINY, W, depth_as_rgb, place_depth, tiny_model, write_drive

FOV = {"out_width": 320, "out_height": 64, "lidar_max_elevation_deg": 60.0}
ORIGIN = (49.0, 8.4, 100.0)
PLACES = list(range(10)) * 2  # keyframe k at x = 5 k shows place k % 10: every place twice, 50 m apart


def _track(xs: np.ndarray, noise_m: float, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    xyz = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], 1)
    lat, lon, alt = enu_to_geodetic(xyz + rng.normal(0, noise_m, xyz.shape) * [1, 1, 0], ORIGIN)
    return {"lat_deg": lat.tolist(), "lon_deg": lon.tolist(), "alt_m": alt.tolist(), "x": xs.tolist(),
            "y": [0.0] * len(xs), "z": [0.0] * len(xs), "source": "/gps/fix"}


def query_log(path, first_place: int, n: int, gnss_offset_m: float | None = 0.0):
    """Frames k = 0..n-1 at x = 5 (first_place + k) showing place (first_place + k) % 10; /gps/fix unless None."""
    store = store_for(False)
    dt = 500_000_000
    msgs = [("/tf_static", "tf2_msgs/msg/TFMessage", T0_NS,
             tf_msg(store, [transform_stamped(store, False, T0_NS, "base_link", "camera", T_BASE_CAM)])),
            (CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo", T0_NS + 1, camera_info_msg(store, False, T0_NS, K_TINY, W, H))]
    x0 = 5.0 * first_place
    for j in range(2 * n + 2):
        s = T0_NS + j * dt // 2
        T = np.eye(4)
        T[0, 3] = x0 + 10.0 * (s - T0_NS) * 1e-9
        msgs.append((ODOM_TOPIC, "nav_msgs/msg/Odometry", s + 2, odometry_msg(store, False, s, T, parent="odom")))
        if gnss_offset_m is not None:
            lat, lon, alt = enu_to_geodetic(np.array([[T[0, 3] + gnss_offset_m, 1.5, 0.0]]), ORIGIN)
            g = store.types
            msgs.append(("/gps/fix", "sensor_msgs/msg/NavSatFix", s + 4, g["sensor_msgs/msg/NavSatFix"](
                header=_header(store, False, s, "gps"), status=g["sensor_msgs/msg/NavSatStatus"](status=0, service=1),
                latitude=float(lat[0]), longitude=float(lon[0]), altitude=float(alt[0]),
                position_covariance=np.diag([4.0, 4.0, 16.0]).reshape(-1), position_covariance_type=2)))
    for k in range(n):
        s = T0_NS + k * dt
        msgs.append((CAMERA_TOPIC, "sensor_msgs/msg/Image", s + 3,
                     image_msg(store, False, s, depth_as_rgb(place_depth((first_place + k) % 10)))))
    msgs.sort(key=lambda m: m[2])
    return write_messages_mcap(path, msgs)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("prior")
    ws = root / "ws"
    for drive, gnss in (("d0", True), ("plain", False)):
        folder = write_drive(ws / "shards", drive, list(range(20)), world_frame="odom", fov=FOV,
                             shown=PLACES if drive == "d0" else None)
        m = json.loads((folder / "manifest.json").read_text())
        if gnss:
            m["gnss_track"] = _track(5.0 * np.arange(20), 0.5)
        (folder / "manifest.json").write_text(json.dumps(seal(m)))  # as ingest writes a drive with GNSS
    tiny_model(ws / "models" / "m0" / "model.pt", seed=0)
    return root, ws


def _cols(path, *names):
    t = read_poses(path)
    return {n: t.column(n).to_pylist() for n in names}


def test_gnss_prior_picks_the_right_copy_of_a_repeated_street(env, run_cli):
    root, ws = env
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", "--name", "geo")
    assert code == 0, err
    code, out, err = run_cli("maps", "show", "geo", "--workspace", str(ws))
    assert code == 0 and "georeference" in out and "WGS84 ENU origin" in out and "over 20 fixes" in out
    log = query_log(root / "second_half.mcap", first_place=10, n=10)
    with_prior, none = root / "gnss.parquet", root / "none.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "geo", "--out", str(with_prior),
                             "--prior", "gnss", "--set", "localize.prior_radius_m=20")
    assert code == 0, err
    assert "GNSS prior on 10/10" in out
    c = _cols(with_prior, "match_keyframe_index", "prior_used", "prior_radius_m", "gnss_estimate_m", "gnss_error_m",
              "noprior_error_m", "error_m")
    assert c["match_keyframe_index"] == list(range(10, 20))  # the second copy, where the car is
    assert c["prior_used"] == [True] * 10 and c["prior_radius_m"] == pytest.approx([20.0] * 10)
    assert max(c["gnss_estimate_m"]) < 3.0 and max(c["gnss_error_m"]) < 2.0
    assert max(c["error_m"]) < 2.0
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "geo", "--out", str(none), "--prior", "none")
    assert code == 0, err
    n = _cols(none, "match_keyframe_index", "prior_used", "gnss_x")
    # identical places: without the prior each image is as close to the first copy as to the second
    assert n["prior_used"] == [False] * 10 and n["gnss_x"] == [None] * 10
    assert all(abs(i - j) in (0, 10) for i, j in zip(n["match_keyframe_index"], range(10, 20)))
    code, out, err = run_cli("evaluate", str(with_prior), "--out", str(root / "ev"))
    assert code == 0, err
    assert "GNSS prior: used for 10 of 10 queries (100.0%)" in out and "GNSS alone (baseline)" in out


def test_prior_none_and_no_gnss_equal_todays_results(env, run_cli):
    root, ws = env
    run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", "--name", "geo")
    keys = ("match_id", "score", "topk_ids", "topk_scores", "image_match_id", "error_m")
    outs = []
    for name, gnss, flag in (("nognss", None, []), ("none", 0.0, ["--prior", "none"])):
        log = query_log(root / f"{name}.mcap", first_place=3, n=8, gnss_offset_m=gnss)
        out_path = root / f"eq-{name}.parquet"
        code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "geo", "--out", str(out_path),
                                 "--sequence", "4", *flag)
        assert code == 0, err
        outs.append(_cols(out_path, *keys))
    assert outs[0] == outs[1]


def test_refusals_and_warnings(env, run_cli):
    root, ws = env
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--drives", "plain", "--model", "m0", "--name", "flat")
    assert code == 0, err
    code, out, err = run_cli("maps", "show", "flat", "--workspace", str(ws))
    assert "none (drive plain has no GNSS track" in out
    log = query_log(root / "q.mcap", first_place=0, n=6)
    p = root / "r.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "flat", "--out", str(p), "--prior", "gnss")
    assert code != 0 and "map flat v0001 is not georeferenced (drive plain has no GNSS track" in err
    assert not p.exists()
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "flat", "--out", str(p))
    assert code == 0 and "GNSS" not in out + err  # auto: no georeference, no prior, nothing to say
    run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", "--name", "geo")
    far = query_log(root / "far.mcap", first_place=0, n=6, gnss_offset_m=5000.0)
    code, out, err = run_cli("localize", str(far), "--workspace", str(ws), "--map", "geo", "--out", str(p))
    assert code == 0, err
    assert "this drive is not inside map geo" in err and "searching the whole map without the prior" in err
    assert _cols(p, "prior_used")["prior_used"] == [False] * 6


def test_a_hand_edited_georef_is_refused_and_a_rebuild_recovers(env, run_cli, tmp_path):
    import shutil

    root, ws = env
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", "--name", "geo")
    assert code == 0, err
    edited = ws / "maps" / "geo-edited"
    shutil.copytree(ws / "maps" / "geo", edited)
    version = (edited / "CURRENT").read_text().strip()
    path = edited / version / "manifest.json"
    m = json.loads(path.read_text())
    assert m["georef"]["georeferenced"] and len(m["content_sha256"]) == 64
    m["georef"]["origin_lat_deg"] += 0.01  # the map moved by ~1 km on the globe: the prior would search elsewhere
    path.write_text(json.dumps(m, indent=2, sort_keys=True) + "\n")
    log = query_log(root / "edited.mcap", first_place=10, n=4)
    out_path = tmp_path / "p.parquet"
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "geo-edited", "--out", str(out_path))
    assert code == 2 and not out_path.exists()
    assert f"{version}/manifest.json: its content does not match its content_sha256 (the file was edited after it " \
           f"was written); rebuild the map: `modalink build-map --name geo-edited --drives d0 --rebuild`" in err and "Traceback" not in err
    code, out, err = run_cli("maps", "verify", "geo-edited", "--workspace", str(ws))
    assert code == 2 and "content_sha256" in err
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", "--name",
                             "geo-edited", "--rebuild")
    assert code == 0, err
    fresh = (edited / "CURRENT").read_text().strip()
    assert fresh != version
    m2 = json.loads((edited / fresh / "manifest.json").read_text())
    assert m2["georef"]["origin_lat_deg"] == pytest.approx(m["georef"]["origin_lat_deg"] - 0.01, abs=1e-12)
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "geo-edited", "--out", str(out_path))
    assert code == 0, err


def test_a_copied_map_folder_says_whose_rows_it_holds(env, run_cli, tmp_path):
    import shutil

    root, ws = env
    code, out, err = run_cli("build-map", "--workspace", str(ws), "--drives", "d0", "--model", "m0", "--name", "geo")
    assert code == 0, err
    shutil.copytree(ws / "maps" / "geo", ws / "maps" / "copied")
    version = (ws / "maps" / "copied" / "CURRENT").read_text().strip()
    log = query_log(root / "copied.mcap", first_place=2, n=4)
    code, out, err = run_cli("localize", str(log), "--workspace", str(ws), "--map", "copied", "--out", str(tmp_path / "p.parquet"))
    assert code == 0, err
    assert f"map copied {version} was built as map 'geo' (a copied or renamed map folder); its rows are map geo's" in err
    assert f"against map geo {version}" in out
    code, out, err = run_cli("maps", "show", "geo", "--workspace", str(ws))
    assert code == 0 and "copied or renamed" not in err  # a map in its own folder: nothing to say
