"""Test helper: re-encode a ROS 2 CDR MCAP drive in Foxglove's protobuf schemas, as a third-party converter
(the Foxglove SDK, nuscenes2mcap) writes them, with the official generated classes and mcap's protobuf
writer. Odometry has no Foxglove schema: it becomes a foxglove.PoseInFrame on ``/pose``."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _ts(msg_stamp, out) -> None:
    out.seconds, out.nanos = int(msg_stamp.sec), int(msg_stamp.nanosec)


def _image(m, as_png: bool):
    import cv2
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    if as_png:
        rgb = np.frombuffer(bytes(m.data), np.uint8).reshape(m.height, m.step)[:, :m.width * 3].reshape(m.height, m.width, 3)
        ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
        assert ok
        out = CompressedImage(frame_id=m.header.frame_id, data=png.tobytes(), format="png")
    else:
        out = RawImage(frame_id=m.header.frame_id, width=m.width, height=m.height, encoding=m.encoding,
                       step=m.step, data=bytes(m.data))
    _ts(m.header.stamp, out.timestamp)
    return out


def _cloud(m, T_frame_cloud: np.ndarray | None):
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from scipy.spatial.transform import Rotation

    ros_to_numeric = {1: 2, 2: 1, 3: 4, 4: 3, 5: 6, 6: 5, 7: 7, 8: 8}
    data = np.frombuffer(bytes(m.data), np.uint8).copy()
    out = PointCloud(frame_id=m.header.frame_id, point_stride=m.point_step)
    for f in m.fields:
        out.fields.append(PackedElementField(name=f.name, offset=f.offset, type=ros_to_numeric[f.datatype]))
    if T_frame_cloud is not None:
        # store the points in the cloud's own origin: p_cloud = T^-1 p_frame
        offs = {f.name: f.offset for f in m.fields}
        assert all(f.datatype == 7 for f in m.fields if f.name in "xyz")
        pts = data.reshape(-1, m.point_step)
        xyz = np.stack([pts[:, offs[a]:offs[a] + 4].copy().view("<f4")[:, 0] for a in "xyz"], axis=1).astype(np.float64)
        local = (xyz - T_frame_cloud[:3, 3]) @ T_frame_cloud[:3, :3]
        for i, a in enumerate("xyz"):
            pts[:, offs[a]:offs[a] + 4] = local[:, i].astype("<f4").view(np.uint8).reshape(-1, 4)
        q = Rotation.from_matrix(T_frame_cloud[:3, :3]).as_quat()
        out.pose.position.x, out.pose.position.y, out.pose.position.z = T_frame_cloud[:3, 3]
        out.pose.orientation.x, out.pose.orientation.y, out.pose.orientation.z, out.pose.orientation.w = q
    out.data = data.tobytes()
    _ts(m.header.stamp, out.timestamp)
    return out


def _transforms(m):
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    out = FrameTransforms()
    for t in m.transforms:
        ft = FrameTransform(parent_frame_id=t.header.frame_id, child_frame_id=t.child_frame_id)
        _ts(t.header.stamp, ft.timestamp)
        tr, q = t.transform.translation, t.transform.rotation
        ft.translation.x, ft.translation.y, ft.translation.z = tr.x, tr.y, tr.z
        ft.rotation.x, ft.rotation.y, ft.rotation.z, ft.rotation.w = q.x, q.y, q.z, q.w
        out.transforms.append(ft)
    return out


def _calibration(m):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    out = CameraCalibration(frame_id=m.header.frame_id, width=m.width, height=m.height,
                            distortion_model=m.distortion_model, D=list(m.d), K=list(m.k), R=list(m.r), P=list(m.p))
    _ts(m.header.stamp, out.timestamp)
    return out


def _fix(m):
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix

    out = LocationFix(frame_id=m.header.frame_id, latitude=m.latitude, longitude=m.longitude, altitude=m.altitude,
                      position_covariance=list(m.position_covariance),
                      position_covariance_type=m.position_covariance_type)
    _ts(m.header.stamp, out.timestamp)
    return out


def _pose(m):
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    out = PoseInFrame(frame_id=m.header.frame_id)
    _ts(m.header.stamp, out.timestamp)
    p, q = m.pose.pose.position, m.pose.pose.orientation
    out.pose.position.x, out.pose.position.y, out.pose.position.z = p.x, p.y, p.z
    out.pose.orientation.x, out.pose.orientation.y, out.pose.orientation.z, out.pose.orientation.w = q.x, q.y, q.z, q.w
    return out


def foxglove_copy(src: Path, dst: Path, as_png: bool = False, compression: str = "zstd", chunk_size: int = 1 << 20,
                  T_frame_cloud: np.ndarray | None = None, drop: tuple[str, ...] = (),
                  single_transforms: bool = False) -> Path:
    """``src`` (ROS 2 CDR MCAP) re-encoded in Foxglove protobuf schemas at ``dst``, same log times and stamps.

    ``as_png``: images as foxglove.CompressedImage (lossless PNG) instead of RawImage. ``T_frame_cloud``: the
    clouds' points stored relative to this origin, given as the PointCloud ``pose``. ``drop``: topics left out.
    ``single_transforms``: each transform its own foxglove.FrameTransform message (as nuscenes2mcap writes).
    """
    from mcap.reader import make_reader
    from mcap.writer import CompressionType
    from mcap_protobuf.writer import Writer
    from mcap_ros2.decoder import DecoderFactory

    convert = {
        "sensor_msgs/msg/Image": ("/camera/image", lambda m: _image(m, as_png)),
        "sensor_msgs/msg/PointCloud2": ("/lidar/points", lambda m: _cloud(m, T_frame_cloud)),
        "sensor_msgs/msg/CameraInfo": ("/camera/calibration", _calibration),
        "tf2_msgs/msg/TFMessage": (None, _transforms),
        "sensor_msgs/msg/NavSatFix": ("/gps", _fix),
        "nav_msgs/msg/Odometry": ("/pose", _pose),
    }
    comp = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}[compression]
    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        reader = make_reader(fin, decoder_factories=[DecoderFactory()])
        with Writer(fout, chunk_size=chunk_size, compression=comp) as writer:
            for schema, channel, message, ros_msg in reader.iter_decoded_messages(log_time_order=True):
                if channel.topic in drop or schema.name not in convert:
                    continue
                topic, fn = convert[schema.name]
                out = fn(ros_msg)
                for part in (out.transforms if single_transforms and schema.name == "tf2_msgs/msg/TFMessage" else [out]):
                    writer.write_message(topic or channel.topic, part, log_time=message.log_time,
                                         publish_time=message.publish_time)
    return dst
