"""Writers of tiny real drive logs (MCAP, ROS 1 bag, ROS 2 bag) with known content, for tests.

The drive: a body moving along +x at ``speed_mps``; TF static base_link->camera and base_link->lidar;
nav_msgs/Odometry odom->base_link; a CameraInfo; Images whose pixels are :func:`expected_image` and
PointCloud2 clouds whose points are :func:`expected_cloud`. All numbers are deterministic, so a test
can assert exactly what a reader returns. Messages come from the simulator's own builder and MCAP /
ROS 1 files from its own sinks (stages/simulate: the product's writers); ROS 2 bag folders, which the
simulator does not write, and message variants it never writes (other encodings, padded rows, GPS
without covariance, PoseStamped, Imu) are made here with rosbags.

    write_mcap_drive(path, n_frames=10)                 # one .mcap (uncompressed chunks by default)
    write_ros1_bag_drive(path, n_frames=10)             # a ROS 1 .bag
    write_ros2_bag_drive(path, storage='sqlite3'|'mcap')  # a ROS 2 bag folder
    drive_messages(ros1=False, ...)                     # the (topic, msgtype, log_time_ns, msg) list itself
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from stages.poses.frames import R_BASE_OPTICAL
from stages.simulate.messages import MessageBuilder
from stages.simulate.writer import McapSink, Ros1BagSink

T0_NS = 1_700_000_000_000_000_000
CAMERA_TOPIC = "/camera/image_raw"
CAMERA_INFO_TOPIC = "/camera/camera_info"
LIDAR_TOPIC = "/lidar/points"
ODOM_TOPIC = "/odom"
K_DEFAULT = np.array([[20.0, 0.0, 8.0], [0.0, 20.0, 4.0], [0.0, 0.0, 1.0]])
# base_link -> camera: camera 1.5 m up, optical axes (z forward = base x, x right = base -y, y down = base -z)
T_BASE_CAM = np.eye(4)
T_BASE_CAM[:3, :3] = R_BASE_OPTICAL
T_BASE_CAM[:3, 3] = [0.5, 0.0, 1.5]
T_BASE_LIDAR = np.eye(4)
T_BASE_LIDAR[:3, 3] = [0.0, 0.0, 1.8]


def store_for(ros1: bool):
    """The rosbags typestore the writers use (ROS 1 Noetic or ROS 2 Humble), the product builder's own."""
    return _builder(ros1).store


@functools.cache
def _builder(ros1: bool) -> MessageBuilder:
    """The simulator's message builder: the messages the tests write are the product's own."""
    return MessageBuilder(ros1)


def expected_image(k: int, width: int = 16, height: int = 8) -> np.ndarray:
    """(H, W, 3) uint8 RGB of frame ``k``."""
    r = np.arange(height)[:, None]
    c = np.arange(width)[None, :]
    shape = (height, width)
    rgb = np.stack([np.broadcast_to((k * 7 + r * 3 + c) % 256, shape), np.broadcast_to((k * 11 + 2 * c) % 256, shape),
                    np.broadcast_to((k + 5 * r) % 256, shape)], axis=2)
    return rgb.astype(np.uint8)


def expected_cloud(k: int, n_points: int = 40) -> np.ndarray:
    """(N, 3) float32 xyz of scan ``k`` in the lidar frame."""
    i = np.arange(n_points, dtype=np.float64)
    return np.stack([5.0 + 0.25 * i + k, np.sin(i) * 2.0, 0.1 * (i % 5) - 0.5], axis=1).astype(np.float32)


def _header(store, ros1: bool, stamp_ns: int, frame: str):
    return _builder(ros1).header(stamp_ns, frame)


def image_msg(store, ros1: bool, stamp_ns: int, rgb: np.ndarray, encoding: str = "rgb8", pad: int = 0,
              frame: str = "camera"):
    """sensor_msgs/Image of ``rgb`` in ``encoding`` with ``pad`` bytes of row padding.

    rgb8 without padding is the simulator's own message; the other encodings and padded rows, which the
    simulator never writes, are built here to test the decoder.
    """
    if encoding == "rgb8" and pad == 0:
        return _builder(ros1).image(stamp_ns, rgb, frame)
    h, w, _ = rgb.shape
    if encoding == "rgb8":
        px = rgb
    elif encoding == "bgr8":
        px = rgb[:, :, ::-1]
    elif encoding == "rgba8":
        px = np.concatenate([rgb, np.full((h, w, 1), 255, np.uint8)], axis=2)
    elif encoding == "bgra8":
        px = np.concatenate([rgb[:, :, ::-1], np.full((h, w, 1), 255, np.uint8)], axis=2)
    elif encoding == "mono8":
        px = rgb[:, :, :1]
    elif encoding.startswith("bayer_"):  # each pixel keeps the one colour its filter passes
        pattern = encoding[len("bayer_"):len("bayer_") + 4]
        px = np.zeros((h, w, 1), np.uint8)
        for k, c in enumerate(pattern):
            r, col = divmod(k, 2)
            px[r::2, col::2, 0] = rgb[r::2, col::2, "rgb".index(c)]
    else:
        px = rgb
    rows = px.reshape(h, -1)
    step = rows.shape[1] + pad
    buf = np.zeros((h, step), np.uint8)
    buf[:, :rows.shape[1]] = rows
    Image = store.types["sensor_msgs/msg/Image"]
    return Image(header=_header(store, ros1, stamp_ns, frame), height=h, width=w, encoding=encoding,
                 is_bigendian=0, step=step, data=buf.reshape(-1))


def cloud_msg(store, ros1: bool, stamp_ns: int, xyz: np.ndarray, frame: str = "lidar"):
    """sensor_msgs/PointCloud2 with x, y, z, intensity float32 (point_step 16), intensity 1."""
    return _builder(ros1).cloud(stamp_ns, xyz, np.ones(len(xyz), np.float32), frame)


def camera_info_msg(store, ros1: bool, stamp_ns: int, K: np.ndarray, width: int, height: int, frame: str = "camera"):
    """sensor_msgs/CameraInfo with K and P = [K | 0]."""
    return _builder(ros1).camera_info(stamp_ns, K, width, height, frame)


def _quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def transform_stamped(store, ros1: bool, stamp_ns: int, parent: str, child: str, T: np.ndarray):
    """geometry_msgs/TransformStamped of T_parent_child."""
    return _builder(ros1).transform(stamp_ns, parent, child, T)


def tf_msg(store, transforms: list):
    """tf2_msgs/TFMessage of TransformStamped messages."""
    return store.types["tf2_msgs/msg/TFMessage"](transforms=transforms)


def odometry_msg(store, ros1: bool, stamp_ns: int, T: np.ndarray, parent: str = "odom", child: str = "base_link"):
    """nav_msgs/Odometry with pose T_parent_child and a zero twist."""
    return _builder(ros1).odometry(stamp_ns, T, np.zeros(3), np.zeros(3), parent, child)


def body_pose(t_s: float, speed_mps: float) -> np.ndarray:
    """T_odom_base at time ``t_s``: straight along +x."""
    T = np.eye(4)
    T[0, 3] = speed_mps * t_s
    return T


def drive_messages(ros1: bool = False, n_frames: int = 10, rate_hz: float = 10.0, speed_mps: float = 10.0,
                   width: int = 16, height: int = 8, n_points: int = 40, encoding: str = "rgb8", pad: int = 0,
                   camera_topics: tuple[str, ...] = (CAMERA_TOPIC,), lidar_topics: tuple[str, ...] = (LIDAR_TOPIC,),
                   with_info: bool = True, with_tf: bool = True, with_odom: bool = True,
                   odom_rate_factor: int = 2, duplicate_camera_frames: tuple[int, ...] = (),
                   nan_cloud_frames: tuple[int, ...] = ()) -> list[tuple[str, str, int, object]]:
    """The messages of a tiny drive, sorted by log time: (topic, msgtype, log_time_ns, message)."""
    store = store_for(ros1)
    out = []
    dt = int(1e9 / rate_hz)
    if with_tf:
        out.append(("/tf_static", "tf2_msgs/msg/TFMessage", T0_NS, tf_msg(store, [
            transform_stamped(store, ros1, T0_NS, "base_link", "camera", T_BASE_CAM),
            transform_stamped(store, ros1, T0_NS, "base_link", "lidar", T_BASE_LIDAR)])))
    if with_info:
        out.append((CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo", T0_NS + 1,
                    camera_info_msg(store, ros1, T0_NS, K_DEFAULT, width, height)))
    if with_odom:
        n_odom = n_frames * odom_rate_factor + 2
        for j in range(n_odom):
            s = T0_NS + j * dt // odom_rate_factor
            out.append((ODOM_TOPIC, "nav_msgs/msg/Odometry", s + 2,
                        odometry_msg(store, ros1, s, body_pose((s - T0_NS) * 1e-9, speed_mps))))
    for k in range(n_frames):
        s = T0_NS + k * dt
        for topic in camera_topics:
            m = image_msg(store, ros1, s, expected_image(k, width, height), encoding, pad)
            out.append((topic, "sensor_msgs/msg/Image", s + 3, m))
            if k in duplicate_camera_frames:
                out.append((topic, "sensor_msgs/msg/Image", s + 4, m))
        for topic in lidar_topics:
            xyz = expected_cloud(k, n_points)
            if k in nan_cloud_frames:
                xyz = np.full_like(xyz, np.nan)
            out.append((topic, "sensor_msgs/msg/PointCloud2", s + 5, cloud_msg(store, ros1, s, xyz)))
    out.sort(key=lambda m: m[2])
    return out


def _serialize(store, msg, msgtype: str, ros1: bool) -> bytes:
    return _builder(ros1).serialize(msg, msgtype)


def write_messages_mcap(path: Path, messages, compression: str = "none", chunk_size: int = 1 << 20,
                        index: bool = True, heavy_chunks: bool = False, crcs: bool = True,
                        writer_options: dict | None = None) -> Path:
    """Write (topic, msgtype, log_time_ns, msg) ROS 2 messages into an MCAP with the simulator's sink.

    ``index=False``: the footer then points at no summary (a file read by streaming, like a live recording).
    ``writer_options`` go to mcap's Writer (``index_types``, ``repeat_channels``, ...).
    """
    path = Path(path)
    with open(path, "wb") as f:
        sink = McapSink(f, compression=compression, chunk_size=chunk_size, heavy_chunks=heavy_chunks, crcs=crcs,
                        writer_options=writer_options)
        for topic, msgtype, stamp, msg in messages:
            sink.write(topic, msgtype, stamp, msg)
        sink.finish()
    if not index:
        _strip_summary(path)
    return path


def _strip_summary(path: Path) -> None:
    """Rewrite an MCAP's footer to summary_start = 0 (a file without a summary, like a live recording)."""
    import struct

    data = bytearray(path.read_bytes())
    foot = len(data) - 8 - 29
    struct.pack_into("<QQI", data, foot + 9, 0, 0, 0)  # no summary, no summary CRC
    path.write_bytes(bytes(data))


def write_messages_ros1_mcap(path: Path, messages) -> Path:
    """Write (topic, msgtype, log_time_ns, msg) ROS 1 messages into an MCAP as ``mcap convert drive.bag``
    does: profile ros1, ``ros1msg`` schemas named ``pkg/Type``, ROS 1 message encoding (mcap's own writer)."""
    from mcap.writer import Writer

    store = store_for(True)
    path = Path(path)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros1", library="modalink-tests")
        channels: dict[str, int] = {}
        for topic, msgtype, stamp, msg in messages:
            if topic not in channels:
                text, _ = store.generate_msgdef(msgtype, ros_version=1)
                schema = w.register_schema(msgtype.replace("/msg/", "/"), "ros1msg", text.encode())
                channels[topic] = w.register_channel(topic, "ros1", schema)
            w.add_message(channels[topic], log_time=stamp, publish_time=stamp, data=bytes(store.serialize_ros1(msg, msgtype)))
        w.finish()
    return path


def write_mcap_drive(path: Path, n_frames: int = 10, compression: str = "none", chunk_size: int = 1 << 20,
                     index: bool = True, heavy_chunks: bool = False, crcs: bool = True,
                     writer_options: dict | None = None, **kw) -> Path:
    """A tiny drive as an MCAP file (ROS 2 CDR). ``kw`` go to :func:`drive_messages`."""
    return write_messages_mcap(path, drive_messages(ros1=False, n_frames=n_frames, **kw), compression,
                               chunk_size, index, heavy_chunks, crcs, writer_options)


def write_messages_ros1(path: Path, messages) -> Path:
    """Write (topic, msgtype, log_time_ns, msg) ROS 1 messages into a .bag with the simulator's sink."""
    path = Path(path)
    sink = Ros1BagSink(path)
    for topic, msgtype, stamp, msg in messages:
        sink.write(topic, msgtype, stamp, msg)
    sink.finish()
    return path


def write_ros1_bag_drive(path: Path, n_frames: int = 10, **kw) -> Path:
    """A tiny drive as a ROS 1 bag (the simulator's sink: rosbags' rosbag1 writer)."""
    return write_messages_ros1(path, drive_messages(ros1=True, n_frames=n_frames, **kw))


def write_ros2_bag_drive(path: Path, n_frames: int = 10, storage: str = "sqlite3", **kw) -> Path:
    """A tiny drive as a ROS 2 bag folder with sqlite3 or mcap storage (rosbags' rosbag2 writer)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = store_for(False)
    plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
    path = Path(path)
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for topic, msgtype, stamp, msg in drive_messages(ros1=False, n_frames=n_frames, **kw):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=store)
            w.write(conns[topic], stamp, _serialize(store, msg, msgtype, False))
    return path


def pose_stamped_msg(store, ros1: bool, stamp_ns: int, T: np.ndarray, frame: str = "map"):
    """geometry_msgs/PoseStamped of T_frame_body."""
    g = store.types
    q = _quat(T[:3, :3])
    pose = g["geometry_msgs/msg/Pose"](position=g["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                                       orientation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    return g["geometry_msgs/msg/PoseStamped"](header=_header(store, ros1, stamp_ns, frame), pose=pose)


def navsatfix_msg(store, ros1: bool, stamp_ns: int, lat: float, lon: float, alt: float, frame: str = "gps",
                  status: int = 0):
    """sensor_msgs/NavSatFix with the given fix status (0 = fix, -1 = no fix)."""
    g = store.types
    return g["sensor_msgs/msg/NavSatFix"](
        header=_header(store, ros1, stamp_ns, frame), status=g["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
        latitude=lat, longitude=lon, altitude=alt, position_covariance=np.zeros(9), position_covariance_type=0)


def imu_msg(store, ros1: bool, stamp_ns: int, R: np.ndarray, frame: str = "gps"):
    """sensor_msgs/Imu with orientation R (ENU) and zero rates."""
    g = store.types
    q = _quat(R)
    v0 = g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return g["sensor_msgs/msg/Imu"](
        header=_header(store, ros1, stamp_ns, frame),
        orientation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]), orientation_covariance=np.zeros(9),
        angular_velocity=v0, angular_velocity_covariance=np.zeros(9), linear_acceleration=v0,
        linear_acceleration_covariance=np.zeros(9))


def index_log(path: Path, **source_cfg):
    """Open ``path`` with the real reader and return its DriveIndex (``source_cfg`` -> SourceConfig)."""
    from schemas.config import SourceConfig
    from stages.sources.open import open_log

    log = open_log(path)
    try:
        return log.index(SourceConfig(**source_cfg))
    finally:
        log.close()


def kitti2mcap_log(out: Path, kitti_drive: Path, frames: int, capsys=None) -> Path:
    """The first ``frames`` frames of the real KITTI drive converted to MCAP (ROS 2 CDR) by kitti2mcap, a
    third-party converter (test extra, Python >= 3.11: the test skips without it)."""
    import sys

    import pytest
    from needs_extra import require_extra

    if sys.version_info < (3, 11):
        pytest.skip("kitti2mcap (test extra) needs Python 3.11")
    kitti2mcap = require_extra("kitti2mcap.cli", "test")
    assert kitti2mcap.main(["--date", "2011_09_26", "--drive", "0013", "--kitti-dir", str(kitti_drive.parents[1]),
                            "--output", str(out), "--frames", str(frames)]) == 0
    if capsys is not None:
        capsys.readouterr()  # its progress lines
    return out
