"""Every bad input gives one clear error (message pinned) or a counted skip."""
from __future__ import annotations

import os

import numpy as np
import pytest

import fixtures_logs as fx
from fixtures_logs import index_log, drive_messages, write_mcap_drive, write_messages_mcap, write_ros1_bag_drive
from schemas.config import SourceConfig
from schemas.errors import CalibrationError, InputError
from stages.sources.mcap_reader import McapDriveLog
from stages.sources.open import open_log


_index = index_log


def test_truncated_mcap(tmp_path):
    p = write_mcap_drive(tmp_path / "drive.mcap", n_frames=4)
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"drive.mcap: the MCAP file is truncated \(no footer and end magic in its last "
                                         r"bytes, \d+ bytes in all\): the recording was cut off; repair it with "
                                         r"`mcap recover drive.mcap -o fixed.mcap`"):
        open_log(p)


def test_bit_flipped_chunk_crc(tmp_path):
    # images and clouds in chunks of their own: image 2's chunk is read only for image 2, and checked then
    p = write_mcap_drive(tmp_path / "drive.mcap", n_frames=6, heavy_chunks=True)
    log = McapDriveLog(p)
    ref = log.index(SourceConfig()).camera[2]
    chunk = log.chunks[ref.handle.ci]
    log.close()
    data = bytearray(p.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length - 10] ^= 0x10  # inside image 2's pixels
    p.write_bytes(bytes(data))
    log = McapDriveLog(p)
    idx = log.index(SourceConfig())  # the index pass reads no image chunk but the first
    with pytest.raises(InputError, match=rf"drive.mcap: CRC mismatch in the MCAP chunk at offset {chunk.chunk_start_offset} "
                                         rf"\(holding /camera/image_raw at log time {ref.handle.log_time} ns\): the "
                                         r"file is corrupt; re-record it or repair it with `mcap recover drive.mcap -o fixed.mcap`"):
        list(log.read_images(idx.camera))
    log.close()


def test_bit_flipped_compressed_chunk(tmp_path):
    p = write_mcap_drive(tmp_path / "z.mcap", n_frames=6, compression="zstd", chunk_size=400)
    log = McapDriveLog(p)
    c = log.chunks[len(log.chunks) // 2]
    log.close()
    data = bytearray(p.read_bytes())
    data[c.chunk_start_offset + c.chunk_length - 20] ^= 0x01
    p.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"z.mcap: (CRC mismatch in|undecodable) the MCAP chunk at offset "
                                         rf"{c.chunk_start_offset} \(holding /\w+ at log time \d+ ns\)"):
        _index(p)


def test_random_bytes_and_empty(tmp_path):
    p = tmp_path / "noise.mcap"
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match=r"noise.mcap: not an MCAP file \(bad magic bytes at offset 0\); give a .mcap "
                                         r"recording, a ROS 1 .bag, a ROS 2 bag folder or a KITTI drive folder"):
        open_log(p)
    e = tmp_path / "empty.mcap"
    e.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty.mcap: the file is empty \(0 bytes\); it holds no MCAP recording"):
        open_log(e)
    b = tmp_path / "empty.bag"
    b.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty.bag: the file is empty \(0 bytes\); it holds no ROS 1 bag"):
        open_log(b)
    n = tmp_path / "noise.bag"
    n.write_bytes(p.read_bytes())
    with pytest.raises(InputError, match=r"noise.bag: cannot read this ROS 1 bag \(.*\); the file is corrupt or not a "
                                         r"ROS 1 bag: re-record it, or repair it with `rosbag reindex`"):
        open_log(n)


def test_truncated_ros1_bag(tmp_path):
    p = write_ros1_bag_drive(tmp_path / "cut.bag", n_frames=4)
    p.write_bytes(p.read_bytes()[:3000])
    with pytest.raises(InputError, match=r"cut.bag: (cannot read this ROS 1 bag|error while reading messages)"):
        _index(p)


def test_paths_that_are_no_log(tmp_path):
    with pytest.raises(InputError, match=r"missing.mcap: no such file or folder; give an .mcap file, a ROS 1 .bag file"):
        open_log(tmp_path / "missing.mcap")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(InputError, match=r"x.txt: unsupported file type .txt; give an .mcap file"):
        open_log(tmp_path / "x.txt")
    with pytest.raises(InputError, match=r"folder is neither a ROS 2 bag \(no metadata.yaml\) nor a KITTI drive"):
        open_log(tmp_path)


def test_missing_camera_lidar_pose_calibration(tmp_path):
    with pytest.raises(InputError, match=r"nocam.mcap: no camera topic \(sensor_msgs/Image or sensor_msgs/CompressedImage\) "
                                         r"in the log; topics: /camera/camera_info \(sensor_msgs/msg/CameraInfo\)"):
        _index(write_mcap_drive(tmp_path / "nocam.mcap", n_frames=3, camera_topics=()))
    with pytest.raises(InputError, match=r"nolidar.mcap: no lidar topic \(sensor_msgs/PointCloud2\) in the log"):
        _index(write_mcap_drive(tmp_path / "nolidar.mcap", n_frames=3, lidar_topics=()))
    with pytest.raises(InputError, match=r"nopose.mcap: no pose source: none of nav_msgs/Odometry, geometry_msgs/PoseStamped, "
                                         r"a dynamic /tf chain above the camera, or sensor_msgs/NavSatFix; record odometry "
                                         r"or choose a topic with --pose-topic"):
        _index(write_mcap_drive(tmp_path / "nopose.mcap", n_frames=3, with_odom=False))
    with pytest.raises(CalibrationError, match=r"noinfo.mcap: no sensor_msgs/CameraInfo for camera /camera/image_raw; the "
                                               r"intrinsics K are needed: record the camera_info topic"):
        _index(write_mcap_drive(tmp_path / "noinfo.mcap", n_frames=3, with_info=False))
    with pytest.raises(CalibrationError, match=r"notf.mcap: no transform between frames 'lidar' and 'camera' in /tf or /tf_static "
                                               r"\(known frames: none\); publish the extrinsic on /tf_static"):
        _index(write_mcap_drive(tmp_path / "notf.mcap", n_frames=3, with_tf=False))


def test_topic_ambiguity_and_choice(tmp_path):
    p = write_mcap_drive(tmp_path / "two.mcap", n_frames=3, camera_topics=("/cam_left/image_raw", "/cam_right/image_raw"))
    with pytest.raises(InputError, match=r"two.mcap: several camera topics: /cam_left/image_raw, /cam_right/image_raw; "
                                         r"choose one with --camera-topic"):
        _index(p)
    idx = _index(p, camera_topic="/cam_right/image_raw")
    assert idx.camera_topic == "/cam_right/image_raw" and len(idx.camera) == 3
    with pytest.raises(InputError, match=r"two.mcap: --camera-topic /odom has type nav_msgs/msg/Odometry, not "
                                         r"sensor_msgs/Image or sensor_msgs/CompressedImage; camera candidates: "
                                         r"/cam_left/image_raw, /cam_right/image_raw"):
        _index(p, camera_topic="/odom")
    with pytest.raises(InputError, match=r"--lidar-topic /velodyne is not in the log; lidar candidates: /lidar/points"):
        _index(p, camera_topic="/cam_left/image_raw", lidar_topic="/velodyne")
    p2 = write_mcap_drive(tmp_path / "twol.mcap", n_frames=3, lidar_topics=("/a/points", "/b/points"))
    with pytest.raises(InputError, match=r"several lidar topics: /a/points, /b/points; choose one with --lidar-topic"):
        _index(p2)


def test_unknown_encoding_and_short_data_in_a_log(tmp_path):
    p = write_mcap_drive(tmp_path / "yuv.mcap", n_frames=2, encoding="yuv420")
    log = open_log(p)
    idx = log.index(SourceConfig())
    with pytest.raises(InputError, match=rf"/camera/image_raw at stamp {idx.camera[0].stamp_ns} ns: unsupported image "
                                         r"encoding 'yuv420'; supported: rgb8, bgr8, rgba8, bgra8, mono8"):
        list(log.read_images(idx.camera))
    log.close()
    msgs = drive_messages(n_frames=2)
    for topic, _mt, _s, m in msgs:
        if topic == "/camera/image_raw":
            m.data = m.data[:100]
    p = write_messages_mcap(tmp_path / "short.mcap", msgs)
    log = open_log(p)
    idx = log.index(SourceConfig())
    with pytest.raises(InputError, match=r"/camera/image_raw at stamp \d+ ns: image data has 100 bytes, fewer than step x "
                                         r"height = 48 x 8 = 384; the message is truncated or malformed"):
        list(log.read_images(idx.camera[:1]))
    log.close()


def test_inspect_cli_prints_roles_and_errors(tmp_path, run_cli):
    p = write_mcap_drive(tmp_path / "town0_drive1.mcap", n_frames=5)
    code, out, err = run_cli("inspect", str(p))
    assert code == 0, err
    assert "drive id: town0_drive1" in out
    assert any(ln.split() == ["/camera/image_raw", "sensor_msgs/msg/Image", "5", "10.00", "0.40"] for ln in out.splitlines())
    assert "camera       /camera/image_raw (sensor_msgs/msg/Image), 5 frames" in out
    assert "pose         /odom: base_link in odom, 12 samples, 5.5 m travelled" in out
    assert "translation [+0.0000 -0.3000 -0.5000] m" in out
    two = write_mcap_drive(tmp_path / "two.mcap", n_frames=2, camera_topics=("/a/image", "/b/image"))
    code, out, err = run_cli("inspect", str(two))
    assert code == 0 and "choose with --camera-topic" in out  # candidates listed (tests/cli/test_inspect_candidates.py)
    code, out, err = run_cli("inspect", str(two), "--camera-topic", "/b/image")
    assert code == 0 and "camera       /b/image" in out
    assert os.path.exists(two)


def test_out_of_order_camera_stamps_stop_or_are_dropped(tmp_path):
    msgs = drive_messages(n_frames=5)
    imgs = [m for t, _mt, _s, m in msgs if t == "/camera/image_raw"]
    imgs[2].header.stamp, imgs[3].header.stamp = imgs[3].header.stamp, imgs[2].header.stamp
    log = open_log(write_messages_mcap(tmp_path / "ooo.mcap", msgs))
    with pytest.raises(InputError, match=r"^/camera/image_raw: 1 message stamp\(s\) go backwards, the first at message 3, "
                                         r"0.300 s into the stream: stamp \d+ ns is 0.1000 s before \d+ ns; fix the "
                                         r"log's clock, or drop them with --set source.backwards_stamps=drop$"):
        log.index(SourceConfig())
    idx = log.index(SourceConfig(backwards_stamps="drop"))
    assert [r.index for r in idx.camera] == [0, 1, 2, 4]  # message 3 is stamped before message 2: dropped
    assert idx.warnings == ["/camera/image_raw: 1 message(s) stamped earlier than one before them dropped "
                            "(the first at 0.300 s into the stream)"]
    assert idx.skipped == {"camera_backwards_stamp": 1}
    log.close()


def test_kitti_date_folder_and_missing_calibration(tmp_path, kitti_drive):
    with pytest.raises(InputError, match=r"2011_09_26: this folder holds KITTI drive folders \(2011_09_26_drive_0013_sync\); "
                                         r"give one drive folder"):
        open_log(kitti_drive.parent)
    fake = tmp_path / "2011_01_01_drive_0001_sync"
    for sub, ext in (("image_02", "png"), ("velodyne_points", "bin"), ("oxts", "txt")):
        (fake / sub / "data").mkdir(parents=True)
        (fake / sub / "timestamps.txt").write_text("2011-01-01 00:00:00.000000000\n")
        (fake / sub / "data" / f"0000000000.{ext}").write_bytes(b"")
    (fake / "oxts" / "data" / "0000000000.txt").write_text(" ".join(["0.5"] * 30))
    with pytest.raises(CalibrationError, match=r"^\S+test_kitti_date_folder_and_mis\d+: KITTI calibration file\(s\) "
                                               r"missing: calib_cam_to_cam.txt, calib_velo_to_cam.txt, "
                                               r"calib_imu_to_velo.txt; put them in this date folder, next to "
                                               r"2011_01_01_drive_0001_sync/ \(KITTI ships the calib_\*.txt files in "
                                               r"each date's <date>_calib.zip\)$"):
        open_log(fake).index(None)


def _replace_first(msgs, topic, fn):
    out, done = [], False
    for t, mt, s, m in msgs:
        if t == topic and not done:
            m, done = fn(m), True
        out.append((t, mt, s, m))
    return out


def test_a_non_finite_static_transform_is_named_where_it_is_needed(tmp_path):
    import dataclasses as dc

    def nan_lidar_edge(m):  # the base_link -> lidar transform (the second of /tf_static) gets a NaN
        t0 = m.transforms[1]
        tr = dc.replace(t0.transform, translation=dc.replace(t0.transform.translation, x=float("nan")))
        return dc.replace(m, transforms=[m.transforms[0], dc.replace(t0, transform=tr), *m.transforms[2:]])

    path = write_messages_mcap(tmp_path / "tf_nan.mcap", _replace_first(drive_messages(n_frames=6), "/tf_static", nan_lidar_edge))
    with pytest.raises(CalibrationError, match=r"\(1 non-finite TF transform\(s\) dropped, the first /tf_static "
                                               r"base_link -> lidar at \d+ ns; re-record the transform\)$"):
        index_log(path)


def test_a_pose_topic_with_no_usable_pose_says_so(tmp_path):
    import dataclasses as dc

    def nan_pose(m):
        p = m.pose.pose
        return dc.replace(m, pose=dc.replace(m.pose, pose=dc.replace(p, position=dc.replace(p.position, x=float("nan")))))

    msgs = [(t, mt, s, nan_pose(m) if t == "/odom" else m) for t, mt, s, m in drive_messages(n_frames=6)]
    with pytest.raises(InputError, match=r"^tf_nan.mcap: pose topic /odom has 14 message\(s\) but no usable pose "
                                         r"\(14 with a NaN/inf position"):
        index_log(write_messages_mcap(tmp_path / "tf_nan.mcap", msgs))


def test_a_garbled_ros2_metadata_file_is_one_line(tmp_path):
    from fixtures_logs import write_ros2_bag_drive

    bag = write_ros2_bag_drive(tmp_path / "bag", n_frames=4)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [[[ :\n  - x\n")
    with pytest.raises(InputError) as exc:
        open_log(bag)
    line = str(exc.value)
    assert "\n" not in line and line.startswith("bag: cannot read this ROS 2 bag (") and "re-record it" in line


def test_a_pose_that_jumps_is_refused_naming_where(tmp_path):
    import dataclasses as dc

    odom = iter(range(10**6))

    def far(m):
        if next(odom) != 6:
            return m
        p = m.pose.pose
        return dc.replace(m, pose=dc.replace(m.pose, pose=dc.replace(p, position=dc.replace(p.position, x=1e12))))

    msgs = [(t, mt, s, far(m) if t == "/odom" else m) for t, mt, s, m in drive_messages(n_frames=6)]
    with pytest.raises(InputError, match=r"^jump.mcap: /odom: the pose jumps 1e\+12 m in 0.050 s at stamp \d+ ns "
                                         r"\(2 such jump\(s\)\); the pose source is broken there"):
        index_log(write_messages_mcap(tmp_path / "jump.mcap", msgs))


def _uncalibrated_first(ros1: bool, n_uncalibrated: int, calibrated: bool = True):
    """The tiny drive whose first ``n_uncalibrated`` CameraInfos have K = 0 (camera_info_manager before its
    calibration loads) and whose calibrated one comes after frame 3."""
    store = fx.store_for(ros1)
    out = []
    for topic, mt, t, m in fx.drive_messages(ros1=ros1, n_frames=8):
        if topic != fx.CAMERA_INFO_TOPIC:
            out.append((topic, mt, t, m))
            continue
        for j in range(n_uncalibrated):
            out.append((topic, mt, t + j * 200_000_000, fx.camera_info_msg(store, ros1, fx.T0_NS, np.zeros((3, 3)), 16, 8)))
        if calibrated:
            out.append((topic, mt, t + 350_000_000, m))
    return sorted(out, key=lambda m: m[2])


WRITE = {
    "mcap": lambda p, m: fx.write_messages_mcap(p / "d.mcap", m, compression="zstd", chunk_size=600, heavy_chunks=True),
    "mcap_streamed": lambda p, m: fx.write_messages_mcap(p / "s.mcap", m, index=False),
    "ros1": lambda p, m: fx.write_messages_ros1(p / "d.bag", m),
}


@pytest.mark.parametrize("kind", sorted(WRITE))
def test_camera_infos_before_the_calibration_loads_are_skipped(tmp_path, kind):
    ros1 = kind == "ros1"
    idx = fx.index_log(WRITE[kind](tmp_path, _uncalibrated_first(ros1, 2)))
    np.testing.assert_allclose(idx.camera_calibration.K, fx.K_DEFAULT)
    assert f"{fx.CAMERA_INFO_TOPIC}: the first 2 CameraInfo message(s) had no usable intrinsics (K zero or a zero " \
           "image size): the first calibrated one is used" in idx.warnings
    (tmp_path / "none").mkdir()
    with pytest.raises(CalibrationError, match=rf"{fx.CAMERA_INFO_TOPIC} has no usable intrinsics \(K=\[0.0, 0.0"):
        fx.index_log(WRITE[kind](tmp_path / "none", _uncalibrated_first(ros1, 3, calibrated=False)))


@pytest.mark.parametrize("camera, info", [
    ("/cam_left/image_raw", "/cam_left/camera_info"),
    ("/cam_right/image_raw/compressed", "/cam_right/camera_info"),  # image_transport: one level deeper
    ("/stereo/left/image_rect_color/compressed", "/stereo/left/camera_info"),
    ("/image_raw", None),  # no namespace: which CameraInfo is the user's choice
])
def test_each_camera_takes_the_camera_info_of_its_namespace(camera, info):
    from stages.sources import topics as tp
    from stages.sources.records import TopicInfo

    names = ["/cam_left/image_raw", "/cam_right/image_raw/compressed", "/stereo/left/image_rect_color/compressed",
             "/image_raw"]
    logged = [TopicInfo(t, tp.COMPRESSED_IMAGE if t.endswith("compressed") else tp.IMAGE, 3) for t in names]
    logged += [TopicInfo(t, tp.CAMERA_INFO, 3) for t in ("/cam_left/camera_info", "/cam_right/camera_info",
                                                           "/stereo/left/camera_info", "/stereo/right/camera_info")]
    logged += [TopicInfo("/points", "sensor_msgs/msg/PointCloud2", 3), TopicInfo("/odom", "nav_msgs/msg/Odometry", 3)]
    cfg = SourceConfig(camera_topic=camera)
    if info is None:
        with pytest.raises(InputError, match="several camera_info topics: .*; choose one with --camera-info-topic"):
            tp.select_roles(logged, cfg, "s.mcap")
        return
    assert tp.select_roles(logged, cfg, "s.mcap").camera_info == info


def test_inspect_shows_a_camera_only_log_and_ingest_refuses_it(tmp_path, run_cli):
    log = write_mcap_drive(tmp_path / "nolidar.mcap", n_frames=3, lidar_topics=())
    code, out, err = run_cli("inspect", str(log))
    assert code == 0, err
    assert err == ("modalink: warning: nolidar.mcap: no LiDAR topic (sensor_msgs/PointCloud2): enough for `modalink "
                   "localize`, not for `modalink ingest`, which maps the LiDAR\n")
    assert "  lidar        none" in out and "camera       /camera/image_raw" in out and "K =" in out
    code, out, err = run_cli("ingest", str(log))
    assert code == 2 and "no lidar topic (sensor_msgs/PointCloud2) in the log" in err
