"""MCAP channels in Foxglove's protobuf schemas, as the Foxglove SDK and converters such as nuscenes2mcap
write them (message encoding ``protobuf``, the schema a serialised ``FileDescriptorSet``).

A message is decoded with google.protobuf from the descriptors in the file itself, then handed on in the
shape of the ROS message of the same role (``foxglove.RawImage`` as a ``sensor_msgs/Image``,
``foxglove.PointCloud`` as a ``sensor_msgs/PointCloud2``, ...), so every decoder after it is the ROS one.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from schemas.errors import InputError
from stages.sources.decode import pose_to_matrix

# Foxglove schema -> the ROS 2 type whose role (and decoder) it takes
FOXGLOVE_AS_ROS = {
    "foxglove.RawImage": "sensor_msgs/msg/Image",
    "foxglove.CompressedImage": "sensor_msgs/msg/CompressedImage",
    "foxglove.PointCloud": "sensor_msgs/msg/PointCloud2",
    "foxglove.CameraCalibration": "sensor_msgs/msg/CameraInfo",
    "foxglove.FrameTransform": "tf2_msgs/msg/TFMessage",
    "foxglove.FrameTransforms": "tf2_msgs/msg/TFMessage",
    "foxglove.LocationFix": "sensor_msgs/msg/NavSatFix",
    "foxglove.PoseInFrame": "geometry_msgs/msg/PoseStamped",
}

# foxglove.PackedElementField.NumericType -> sensor_msgs/PointField datatype (the two number them differently)
_NUMERIC_TO_POINTFIELD = {1: 2, 2: 1, 3: 4, 4: 3, 5: 6, 6: 5, 7: 7, 8: 8}


class ProtobufSchemas:
    """Message classes and prefix field numbers of an MCAP file's protobuf schemas, built once per schema."""

    def __init__(self, log_name: str) -> None:
        self.log_name = log_name
        self._classes: dict[int, object] = {}

    def message_class(self, schema, topic: str):
        """The generated class of ``schema`` (an ``mcap.records.Schema`` of encoding ``protobuf``)."""
        if schema.id not in self._classes:
            self._classes[schema.id] = self._build(schema, topic)
        return self._classes[schema.id]

    def _build(self, schema, topic: str):
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
        from google.protobuf.message import DecodeError

        try:
            files = {f.name: f for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file}
            pool = descriptor_pool.DescriptorPool()
            added: set[str] = set()

            def add(name: str) -> None:  # a file's imports go into the pool before it
                if name in added or name not in files:
                    return
                added.add(name)
                for dep in files[name].dependency:
                    add(dep)
                pool.Add(files[name])

            for name in files:
                add(name)
            return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        except (DecodeError, KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{self.log_name}: the protobuf schema {schema.name!r} of topic {topic} is unreadable "
                             f"({type(exc).__name__}: {exc}); the file's schema record is corrupt") from None

    def decode(self, schema, topic: str, data: bytes, log_time_ns: int):
        """The message in its ROS shape (see :func:`as_ros`)."""
        from google.protobuf.message import DecodeError

        cls = self.message_class(schema, topic)
        try:
            msg = cls.FromString(data)
        except (DecodeError, ValueError) as exc:  # ValueError: invalid UTF-8 in a string field
            raise InputError(f"{self.log_name}: cannot deserialise {schema.name} on {topic} at log time "
                             f"{log_time_ns} ns ({type(exc).__name__}: {exc}); the message or its schema is "
                             "corrupt") from None
        return as_ros(schema.name, msg, f"{self.log_name}: {topic} at log time {log_time_ns} ns")

    def stamp_and_frame(self, schema, topic: str, data: bytes, prefix_len: int) -> tuple[int, str]:
        """(stamp ns, frame_id) from a serialised message without decoding its payload: the stamp from
        its first ``prefix_len`` bytes, the frame id from what of ``data`` is given; 0 / '' when absent."""
        desc = self.message_class(schema, topic).DESCRIPTOR
        ts, frame = desc.fields_by_name.get("timestamp"), desc.fields_by_name.get("frame_id")
        stamp = _wire_field(bytes(data[:prefix_len]), ts.number) if ts is not None else None
        name = _wire_field(data, frame.number) if frame is not None else None
        return (_timestamp_ns(stamp) if stamp else 0), (_utf8(name) if name else "")


def _utf8(raw: bytes) -> str:
    return bytes(raw).decode("utf-8", "replace")


def _varint(buf, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise IndexError
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def _wire_field(buf, number: int) -> bytes | None:
    """The bytes of the first length-delimited field ``number`` of a serialised message, reading only as
    far as it; None when ``buf`` ends first (a prefix) or holds no such field."""
    i = 0
    try:
        while i < len(buf):
            key, i = _varint(buf, i)
            field, wire = key >> 3, key & 7
            if wire == 0:
                _, i = _varint(buf, i)
            elif wire == 1:
                i += 8
            elif wire == 5:
                i += 4
            elif wire == 2:
                n, i = _varint(buf, i)
                if field == number:
                    return bytes(buf[i:i + n]) if i + n <= len(buf) else None
                i += n
            else:  # groups (wire types 3, 4) are not in Foxglove's schemas
                return None
    except IndexError:
        return None
    return None


def _timestamp_ns(raw: bytes) -> int:
    """A serialised google.protobuf.Timestamp (seconds = 1, nanos = 2) -> ns."""
    sec = nsec = 0
    i = 0
    try:
        while i < len(raw):
            key, i = _varint(raw, i)
            if key & 7 != 0:
                return 0
            v, i = _varint(raw, i)
            if key >> 3 == 1:
                sec = v - (1 << 64) if v >= 1 << 63 else v
            elif key >> 3 == 2:
                nsec = v - (1 << 64) if v >= 1 << 63 else v
    except IndexError:
        return 0
    return sec * 1_000_000_000 + nsec


# ---- ROS shapes ---------------------------------------------------------------------------------

def _header(msg, frame_field: str = "frame_id") -> SimpleNamespace:
    ts = msg.timestamp
    return SimpleNamespace(stamp=SimpleNamespace(sec=int(ts.seconds), nanosec=int(ts.nanos)),
                           frame_id=str(getattr(msg, frame_field)))


def _xyz(v) -> SimpleNamespace:
    return SimpleNamespace(x=float(v.x), y=float(v.y), z=float(v.z))


def _quaternion(parent, field: str) -> SimpleNamespace:
    # A writer may leave out an identity rotation (proto3 then reads x = y = z = w = 0): read it as identity.
    q = getattr(parent, field)
    if not parent.HasField(field) or (q.x == 0 and q.y == 0 and q.z == 0 and q.w == 0):
        return SimpleNamespace(x=0.0, y=0.0, z=0.0, w=1.0)
    return SimpleNamespace(x=float(q.x), y=float(q.y), z=float(q.z), w=float(q.w))


def _pose(parent, field: str = "pose") -> SimpleNamespace:
    p = getattr(parent, field)
    return SimpleNamespace(position=_xyz(p.position), orientation=_quaternion(p, "orientation"))


def _array(values, n: int, name: str, where: str, optional: bool = False):
    vals = [float(v) for v in values]
    if optional and not vals:
        return None
    if len(vals) != n:
        raise InputError(f"{where}: CameraCalibration {name} has {len(vals)} values, not {n}; "
                         "the calibration is malformed")
    return vals


def _point_cloud(msg, where: str) -> SimpleNamespace:
    stride, data = int(msg.point_stride), np.frombuffer(msg.data, dtype=np.uint8)
    if stride <= 0 and data.size:
        raise InputError(f"{where}: PointCloud point_stride is {stride} with {data.size} data bytes; "
                         "the message is malformed")
    if stride and data.size % stride:
        raise InputError(f"{where}: PointCloud data has {data.size} bytes, not a whole number of "
                         f"{stride}-byte points; the message is truncated")
    fields = []
    for f in msg.fields:
        if int(f.type) not in _NUMERIC_TO_POINTFIELD:
            continue  # UNKNOWN: a field no decoder can read (x, y, z are then reported missing)
        fields.append(SimpleNamespace(name=str(f.name), offset=int(f.offset),
                                      datatype=_NUMERIC_TO_POINTFIELD[int(f.type)], count=1))
    n = data.size // stride if stride else 0
    T = None
    if msg.HasField("pose"):
        T = pose_to_matrix(_pose(msg))
        if np.allclose(T, np.eye(4)):
            T = None
    return SimpleNamespace(header=_header(msg), height=1, width=n, fields=fields, is_bigendian=False,
                           point_step=stride, row_step=n * stride, data=data, is_dense=False,
                           T_frame_cloud=T)


def as_ros(schema_name: str, msg, where: str):
    """A decoded Foxglove message -> an object with the fields of its ROS counterpart (FOXGLOVE_AS_ROS)
    that the ROS decoders read; another schema comes back unchanged."""
    if schema_name == "foxglove.RawImage":
        return SimpleNamespace(header=_header(msg), height=int(msg.height), width=int(msg.width),
                               encoding=str(msg.encoding), is_bigendian=0, step=int(msg.step),
                               data=np.frombuffer(msg.data, dtype=np.uint8))
    if schema_name == "foxglove.CompressedImage":
        return SimpleNamespace(header=_header(msg), format=str(msg.format),
                               data=np.frombuffer(msg.data, dtype=np.uint8))
    if schema_name == "foxglove.PointCloud":
        return _point_cloud(msg, where)
    if schema_name == "foxglove.CameraCalibration":
        return SimpleNamespace(header=_header(msg), width=int(msg.width), height=int(msg.height),
                               distortion_model=str(msg.distortion_model), d=[float(v) for v in msg.D],
                               k=_array(msg.K, 9, "K", where), r=_array(msg.R, 9, "R", where, optional=True),
                               p=_array(msg.P, 12, "P", where, optional=True))
    if schema_name in ("foxglove.FrameTransform", "foxglove.FrameTransforms"):
        items = [msg] if schema_name == "foxglove.FrameTransform" else list(msg.transforms)
        return SimpleNamespace(transforms=[
            SimpleNamespace(header=_header(t, "parent_frame_id"), child_frame_id=str(t.child_frame_id),
                            transform=SimpleNamespace(translation=_xyz(t.translation),
                                                      rotation=_quaternion(t, "rotation")))
            for t in items])
    if schema_name == "foxglove.LocationFix":
        cov = [float(v) for v in msg.position_covariance]
        return SimpleNamespace(header=_header(msg), status=SimpleNamespace(status=0, service=1),
                               latitude=float(msg.latitude), longitude=float(msg.longitude),
                               altitude=float(msg.altitude), position_covariance=cov if len(cov) == 9 else [0.0] * 9,
                               position_covariance_type=int(msg.position_covariance_type) if len(cov) == 9 else 0)
    if schema_name == "foxglove.PoseInFrame":
        return SimpleNamespace(header=_header(msg), pose=_pose(msg))
    return msg


def cloud_in_frame(msg, xyz: np.ndarray) -> np.ndarray:
    """Points of a decoded cloud in its message's frame: a foxglove.PointCloud's ``pose`` (the origin of
    its points in ``frame_id``) applied; a ROS cloud unchanged."""
    T = getattr(msg, "T_frame_cloud", None)
    if T is None or not len(xyz):
        return xyz
    return (xyz.astype(np.float64) @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
