"""Simulated logs are real MCAP / ROS 1 bags: readable by mcap and rosbags, byte-identical on rewrite,
with the specified topics, frames, rates, stamps and calibration."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from stages.simulate.drive import T_BASE_CAM, SimulateConfig, simulate_drive

SMALL = dict(seconds=0.5, width=96, height=32, azimuth_res_deg=2.0)


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.mark.parametrize("suffix", [".mcap", ".bag"])
def test_same_arguments_give_byte_identical_logs(tmp_path, town0, suffix):
    a, b, c = tmp_path / f"a{suffix}", tmp_path / f"b{suffix}", tmp_path / f"c{suffix}"
    cfg = SimulateConfig(town=0, drive=1, **SMALL)
    sa = simulate_drive(cfg, a, town=town0)
    simulate_drive(cfg, b, town=town0)
    simulate_drive(SimulateConfig(town=0, drive=2, **SMALL), c, town=town0)
    assert sa.frames == 5 and a.stat().st_size > 50_000
    assert _sha(a) == _sha(b)
    assert _sha(a) != _sha(c)
    assert not list(tmp_path.glob(".tmp-*"))  # atomic: no temp left behind


def test_mcap_decodes_with_mcap_ros2_and_has_expected_content(tmp_path, town0):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = tmp_path / "d.mcap"
    s = simulate_drive(SimulateConfig(town=0, drive=0, **SMALL), path, town=town0)
    counts: dict[str, int] = {}
    schemas: dict[str, str] = {}
    stamps: dict[str, list[int]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, msg in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            if channel.topic in ("/tf_static", "/tf"):
                t = msg.transforms[0]
                stamp = t.header.stamp.sec * 1_000_000_000 + t.header.stamp.nanosec
            else:
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            assert stamp == message.log_time  # header stamps are log times
            stamps.setdefault(channel.topic, []).append(stamp)
            if channel.topic == "/camera/camera_info":
                assert np.allclose(np.reshape(msg.k, (3, 3)), [[55.652, 0, 47.5], [0, 55.652, 15.5], [0, 0, 1]], atol=1e-3)
                assert msg.header.frame_id == "camera_optical" and (msg.width, msg.height) == (96, 32)
            if channel.topic == "/camera/image_raw":
                assert (msg.encoding, msg.width, msg.height, msg.step, len(msg.data)) == ("rgb8", 96, 32, 288, 96 * 32 * 3)
            if channel.topic == "/velodyne_points":
                assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity"] and msg.point_step == 16
                assert msg.header.frame_id == "velodyne" and msg.width * 16 == len(msg.data) and msg.width > 3000
            if channel.topic == "/tf_static":
                by_child = {t.child_frame_id: t for t in msg.transforms}
                cam = by_child["camera_optical"].transform.translation
                lid = by_child["velodyne"].transform.translation
                assert (cam.x, cam.y, cam.z) == pytest.approx(tuple(T_BASE_CAM[:3, 3]))
                assert (lid.x, lid.y, lid.z) == pytest.approx((0.80, 0.0, 1.73))
            if channel.topic == "/odom":
                assert (msg.header.frame_id, msg.child_frame_id) == ("map", "base_link")
    assert counts == {"/tf_static": 1, "/odom": 51, "/tf": 51, "/gps/fix": 5, "/velodyne_points": 5,
                      "/camera/image_raw": 5, "/camera/camera_info": 5}
    assert counts == s.messages
    assert schemas["/velodyne_points"] == "sensor_msgs/msg/PointCloud2"
    assert schemas["/odom"] == "nav_msgs/msg/Odometry" and schemas["/gps/fix"] == "sensor_msgs/msg/NavSatFix"
    cam, lid, odom = (np.array(stamps[t]) for t in ("/camera/image_raw", "/velodyne_points", "/odom"))
    assert np.all(cam - lid == 4_000_000)  # camera 4 ms after the scan
    assert np.all(np.diff(lid) == 100_000_000) and np.all(np.diff(odom) == 10_000_000)  # 10 Hz, 100 Hz


def test_ros1_bag_reads_with_anyreader(tmp_path, town0):
    from rosbags.highlevel import AnyReader

    from stages.simulate.messages import typestore

    path = tmp_path / "d.bag"
    simulate_drive(SimulateConfig(town=0, drive=0, compressed=True, **SMALL), path, town=town0)
    with AnyReader([path], default_typestore=typestore(ros1=True)) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics["/camera/image_raw/compressed"] == "sensor_msgs/msg/CompressedImage"
        assert topics["/velodyne_points"] == "sensor_msgs/msg/PointCloud2"
        counts: dict[str, int] = {}
        for conn, t_ns, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/camera/camera_info":
                assert np.isclose(msg.K[0], 55.652, atol=1e-3)  # ROS 1 field names
            if conn.topic == "/camera/image_raw/compressed":
                import cv2

                img = cv2.imdecode(np.asarray(msg.data, np.uint8), cv2.IMREAD_COLOR)
                assert msg.format == "jpeg" and img.shape == (32, 96, 3)
                assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == t_ns
    assert counts["/odom"] == 51 and counts["/velodyne_points"] == 5 and counts["/camera/image_raw/compressed"] == 5


def test_cli_simulate_writes_log_and_contact_sheet(tmp_path, run_cli):
    import cv2

    out, sheet = tmp_path / "x.mcap", tmp_path / "sheet.png"
    code, stdout, _ = run_cli("simulate", "--town", "0", "--drive", "1", "--out", str(out), "--seconds", "0.5",
                              "--width", "96", "--height", "32", "--azimuth-res", "2", "--workers", "1",
                              "--preview", str(sheet), "--preview-frames", "2")
    assert code == 0, stdout
    assert "wrote" in stdout and "5 frames" in stdout
    img = cv2.imread(str(sheet))
    assert img.shape[1] == 2 * 96 + 4 and img.shape[0] == 2 * (32 + 22) + 26


@pytest.mark.parametrize("args, message", [
    (["--out", "x.txt"], r"x\.txt: unknown log format '\.txt'; use a \.mcap \(ROS 2 CDR\) or \.bag \(ROS 1\) name"),
    (["--out", "x.mcap", "--rate", "0"], r"simulate: --rate 0.0: must be in \(0, 100\] Hz"),
    (["--out", "x.mcap", "--speed", "50"], r"simulate: --speed 50.0: must be in \(0, 30\] m/s"),
    (["--out", "x.mcap", "--seconds", "0.01"],
     r"simulate: a 0.010 s drive holds no camera/LiDAR frame \(the first comes at 0.054 s\); make --seconds or "
     r"--length-m larger"),
    # ROS time's seconds are an int32: drive D of town T starts D days and T s after 2023-11-14
    (["--out", "x.mcap", "--town", "4294967296"],
     r"simulate: --town 4294967296 --drive 0: the drive would start past ROS time's int32 seconds "
     r"\(town \+ 86400 x drive must be <= 446,483,647\)"),
    (["--out", "x.mcap", "--drive", "5168"], r"--town 0 --drive 5168: the drive would start past ROS time"),
    (["--out", "x.mcap", "--seconds", "inf"], r"simulate: --seconds inf: must be in \(0, 1e7\) s"),
    (["--out", "x.mcap", "--jpeg-quality", "500"], r"simulate: --jpeg-quality 500: must be in \[1, 100\]"),
])
def test_cli_simulate_errors(tmp_path, run_cli, args, message):
    import re

    args = [a if not a.startswith("x.") else str(tmp_path / a) for a in args]
    code, _out, err = run_cli("simulate", *args)
    assert code != 0
    assert re.search("modalink: error: .*" + message, err), err
    assert not list(tmp_path.glob("x.*"))


def test_each_town_is_its_own_place(tmp_path, run_cli):
    # a drive of town 3 against town 0's map: another world frame (no ground truth) and GNSS fixes kilometres off
    from mcap_ros2.decoder import DecoderFactory
    from mcap.reader import make_reader

    from stages.simulate.drive import town_gps_origin_deg, town_world_frame

    assert town_world_frame(0) == "map" and town_world_frame(3) == "map_town3"
    assert town_gps_origin_deg(0) == (49.0110, 8.4160)
    origins = np.array([town_gps_origin_deg(t) for t in range(0, 1200, 7)])
    gaps = np.abs(origins[:, None] - origins[None])
    assert ((gaps[..., 0] >= 0.05 - 1e-9) | (gaps[..., 1] >= 0.08 - 1e-9) | np.eye(len(origins), dtype=bool)).all()
    log = tmp_path / "t3.mcap"
    code, _out, err = run_cli("simulate", "--town", "3", "--drive", "0", "--seconds", "0.3", "--width", "32",
                              "--height", "16", "--azimuth-res", "2", "--no-shadows", "--out", str(log))
    assert code == 0, err
    with open(log, "rb") as f:
        frames, lats = set(), []
        for _s, _c, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/odom", "/gps/fix"]):
            if hasattr(msg, "latitude"):
                lats.append(msg.latitude)
            else:
                frames.add(msg.header.frame_id)
    assert frames == {"map_town3"} and lats and abs(np.mean(lats) - (49.0110 + 0.15)) < 0.01
