"""Pure decoders from deserialised ROS messages (rosbags typestore objects, ROS 1 or ROS 2) to numpy.

Every function takes a message object as rosbags returns it (same shape for MCAP, ROS 1 and ROS 2 logs)
and returns arrays; bad content raises :class:`InputError` naming the topic and stamp.
"""
from __future__ import annotations

import math
import struct

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.errors import InputError
from stages.sources.records import CameraCalibration

# bytes per pixel and the channel order of each supported raw encoding
IMAGE_ENCODINGS: dict[str, tuple[int, str]] = {  # encoding -> (bytes per pixel, channel order)
    "rgb8": (3, "rgb"),
    "bgr8": (3, "bgr"),
    "rgba8": (4, "rgba"),
    "bgra8": (4, "bgra"),
    "mono8": (1, "mono"),
    # cv_bridge's OpenCV type names: 3 and 4 channels are its BGR(A) order
    "8uc1": (1, "mono"),
    "8uc3": (3, "bgr"),
    "8uc4": (4, "bgra"),
    # raw colour-filter mosaics (camera drivers' unprocessed output), demosaiced with OpenCV
    "bayer_rggb8": (1, "bayer_rggb"),
    "bayer_bggr8": (1, "bayer_bggr"),
    "bayer_gbrg8": (1, "bayer_gbrg"),
    "bayer_grbg8": (1, "bayer_grbg"),
    # packed 4:2:2 (usb_cam, v4l2_camera): ROS "yuv422" is UYVY, "yuv422_yuy2" YUYV
    "yuv422": (2, "uyvy"),
    "uyvy": (2, "uyvy"),
    "yuv422_yuy2": (2, "yuyv"),
    "yuyv": (2, "yuyv"),
}
# 16 bits per channel (machine-vision cameras): the high byte of each sample, as cv_bridge's 16 -> 8 bit
IMAGE_ENCODINGS.update({f"{name}16": (2 * bpp, f"{order}16") for name, (bpp, order) in [
    ("rgb", (3, "rgb")), ("bgr", (3, "bgr")), ("rgba", (4, "rgba")), ("bgra", (4, "bgra")), ("mono", (1, "mono")),
    ("bayer_rggb", (1, "bayer_rggb")), ("bayer_bggr", (1, "bayer_bggr")), ("bayer_gbrg", (1, "bayer_gbrg")),
    ("bayer_grbg", (1, "bayer_grbg"))]})
_YUV422_TO_RGB = {"uyvy": "COLOR_YUV2RGB_UYVY", "yuyv": "COLOR_YUV2RGB_YUY2"}
# OpenCV names a Bayer pattern by the second row's second and third pixels, so ROS rggb is its "BG"
_BAYER_TO_RGB = {"bayer_rggb": "COLOR_BayerBG2RGB", "bayer_bggr": "COLOR_BayerRG2RGB",
                 "bayer_gbrg": "COLOR_BayerGR2RGB", "bayer_grbg": "COLOR_BayerGB2RGB"}

# the image type decoded with cv2 (jpeg / png) instead of from raw pixels
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"

# sensor_msgs/PointField datatype -> numpy base type
_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def normalize_msgtype(name: str) -> str:
    """'sensor_msgs/Image' (ROS 1 style) -> 'sensor_msgs/msg/Image'; ROS 2 names are unchanged."""
    parts = name.strip("/").split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return "/".join(parts)


def normalize_frame(frame_id: str) -> str:
    """TF frame names without the ROS 1 leading slash ('/base_link' -> 'base_link')."""
    return frame_id.strip().lstrip("/")


def time_to_ns(stamp) -> int:
    """builtin_interfaces/Time (``sec``/``nanosec``, also how rosbags exposes ROS 1 time) -> int ns."""
    sec = getattr(stamp, "sec", None)
    if sec is None:
        sec = getattr(stamp, "secs")
        nsec = getattr(stamp, "nsecs")
    else:
        nsec = stamp.nanosec
    return int(sec) * 1_000_000_000 + int(nsec)


def header_stamp_ns(msg, fallback_ns: int) -> int:
    """The message's header stamp in ns, or ``fallback_ns`` (the log time) when the stamp is unset (0)."""
    header = getattr(msg, "header", None)
    if header is None:
        return int(fallback_ns)
    ns = time_to_ns(header.stamp)
    return ns if ns > 0 else int(fallback_ns)


def parse_header_prefix(raw: bytes | memoryview, ros1: bool) -> tuple[int, str] | None:
    """Stamp (ns) and frame_id from the first bytes of a serialised message whose first field is a Header.

    Lets an index pass learn a heavy message's stamp from ~100 bytes without reading its pixels.
    ROS 2 CDR: 4-byte encapsulation, int32 sec, uint32 nanosec, uint32 len + chars (NUL included).
    ROS 1: uint32 seq, uint32 secs, uint32 nsecs, uint32 len + chars. Returns None when too short.
    """
    raw = bytes(raw)
    if ros1:
        if len(raw) < 16:
            return None
        _seq, sec, nsec, n = struct.unpack_from("<IIII", raw, 0)
        start = 16
    else:
        if len(raw) < 16:
            return None
        endian = "<" if raw[1] in (1, 3) else ">"
        sec, nsec, n = struct.unpack_from(endian + "iII", raw, 4)
        start = 16
    name = raw[start:start + n].split(b"\0", 1)[0].decode("utf-8", "replace") if n < 4096 else ""
    return int(sec) * 1_000_000_000 + int(nsec), name


def prefix_stamp(raw: bytes | memoryview, log_time_ns: int, ros1: bool) -> tuple[int, str]:
    """(stamp_ns, frame_id) of a heavy message from its first bytes: the header stamp, or the log time
    when the header's stamp is unset (0) or the prefix too short; frame_id '' when unknown."""
    hdr = parse_header_prefix(raw, ros1=ros1)
    if hdr is None:
        return int(log_time_ns), ""
    return (hdr[0] if hdr[0] > 0 else int(log_time_ns)), hdr[1]


def decode_any_image(msg, msgtype: str, topic: str = "", stamp_ns: int = 0) -> np.ndarray:
    """sensor_msgs/Image or sensor_msgs/CompressedImage (by ``msgtype``, ROS 1 or ROS 2 spelling) -> RGB."""
    if normalize_msgtype(msgtype) == COMPRESSED_IMAGE:
        return decode_compressed_image(msg, topic, stamp_ns)
    return decode_image(msg, topic, stamp_ns)


def _where(topic: str, stamp_ns: int) -> str:
    return f"{topic} at stamp {stamp_ns} ns"


def decode_image(msg, topic: str = "", stamp_ns: int = 0) -> np.ndarray:
    """sensor_msgs/Image -> (H, W, 3) uint8 RGB, honouring ``step`` row padding.

    Raises:
        InputError: unknown encoding (lists the supported ones), or data shorter than step x height.
    """
    enc = str(msg.encoding).lower()
    if enc not in IMAGE_ENCODINGS:
        raise InputError(
            f"{_where(topic, stamp_ns)}: unsupported image encoding {msg.encoding!r}; "
            f"supported: {', '.join(IMAGE_ENCODINGS)} (or sensor_msgs/CompressedImage jpeg/png)")
    bpp, order = IMAGE_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if h == 0 or w == 0:
        raise InputError(f"{_where(topic, stamp_ns)}: empty image ({w}x{h}); the camera published no pixels")
    if step < w * bpp:
        raise InputError(
            f"{_where(topic, stamp_ns)}: image step {step} is smaller than width x {bpp} bytes = {w * bpp}; "
            "the message is malformed")
    if data.size < step * h:
        raise InputError(
            f"{_where(topic, stamp_ns)}: image data has {data.size} bytes, fewer than step x height = "
            f"{step} x {h} = {step * h}; the message is truncated or malformed")
    # A strided view skips the row padding without copying it.
    view = np.lib.stride_tricks.as_strided(data, shape=(h, w, bpp), strides=(step, bpp, 1), writeable=False)
    if order.endswith("16"):  # keep each sample's high byte (the second of a little-endian pair)
        view, order = view[:, :, (0 if getattr(msg, "is_bigendian", 0) else 1)::2], order[:-2]
    if order in _YUV422_TO_RGB:
        import cv2

        return cv2.cvtColor(np.ascontiguousarray(view), getattr(cv2, _YUV422_TO_RGB[order]))
    if order == "rgb":
        return np.ascontiguousarray(view)
    if order == "bgr":
        return np.ascontiguousarray(view[:, :, ::-1])
    if order == "rgba":
        return np.ascontiguousarray(view[:, :, :3])
    if order == "bgra":
        return np.ascontiguousarray(view[:, :, 2::-1])
    if order in _BAYER_TO_RGB:
        import cv2

        return cv2.cvtColor(np.ascontiguousarray(view[:, :, 0]), getattr(cv2, _BAYER_TO_RGB[order]))
    return np.ascontiguousarray(np.repeat(view, 3, axis=2))


def decode_compressed_image(msg, topic: str = "", stamp_ns: int = 0) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg or png) -> (H, W, 3) uint8 RGB via cv2."""
    import cv2

    buf = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
    if img is None:
        raise InputError(
            f"{_where(topic, stamp_ns)}: cannot decode CompressedImage (format {msg.format!r}, {buf.size} bytes); "
            "only jpeg and png are supported")
    return np.ascontiguousarray(img[:, :, ::-1])


def camera_info_to_calibration(msg, topic: str = "", where: str = "", rectified: bool = False) -> CameraCalibration:
    """sensor_msgs/CameraInfo of the camera ``topic`` -> CameraCalibration in the pinhole the images are
    used in: ``P[:3, :3]`` for a rectified topic, the raw pinhole or a rectification of raw images
    otherwise (stages/sources/rectify.py).

    Accepts ROS 2 (``k``, ``d``, ``r``, ``p``) and ROS 1 (``K``, ``D``, ``R``, ``P``) field names.
    ``where`` names the log and CameraInfo topic in errors. ``rectified``: the images are used as read
    in ``P[:3, :3]`` whatever the topic, ``D`` and ``R`` say (``source.camera_images = "rectified"``).
    """
    from stages.sources.rectify import plan_rectification

    k = _first_attr(msg, "k", "K")
    p = _first_attr(msg, "p", "P")
    d = _first_attr(msg, "d", "D")
    r = _first_attr(msg, "r", "R")
    frame = normalize_frame(msg.header.frame_id) if getattr(msg, "header", None) is not None else ""
    dist = np.asarray(d, dtype=np.float64).reshape(-1) if d is not None and len(d) else None
    model = str(getattr(msg, "distortion_model", "") or "")
    width, height = int(msg.width), int(msg.height)
    k, p, width, height = binned_window(msg, k, p, width, height)
    K, rect = plan_rectification(k, dist, model, None if r is None else np.asarray(r, np.float64), p, width, height,
                                 topic, where or topic or "camera_info", rectified)
    return CameraCalibration(K=K, width=width, height=height, frame_id=frame, distortion=dist,
                             distortion_model=model, rectification=rect)


def binned_window(msg, k, p, width: int, height: int):
    """(K, P, width, height) of the images a CameraInfo with binning or a region of interest describes.

    REP 104: ``K``, ``P``, ``width`` and ``height`` are the full-resolution calibration; the images are its
    ``roi`` (offsets in full-resolution pixels; all zero: the whole image) binned by ``binning_x/y`` (0 or 1:
    none). As ``image_geometry``: cx -= x_offset, then row 0 of K and P / binning_x, row 1 / binning_y. The
    distortion acts on normalised coordinates, which this leaves unchanged, so D still applies.
    """
    bx = max(int(getattr(msg, "binning_x", 0) or 0), 1)
    by = max(int(getattr(msg, "binning_y", 0) or 0), 1)
    roi = getattr(msg, "roi", None)
    ox, oy, rw, rh = (int(getattr(roi, f, 0) or 0) for f in ("x_offset", "y_offset", "width", "height")) \
        if roi is not None else (0, 0, 0, 0)
    if rw <= 0 or rh <= 0:
        ox = oy = 0  # no region: the whole image
    if bx == 1 and by == 1 and ox == oy == 0 and (rw <= 0 or rh <= 0 or (rw, rh) == (width, height)):
        return k, p, width, height

    def window(m, cols):
        if m is None or not len(m):
            return m
        a = np.asarray(m, np.float64).reshape(3, cols).copy()
        a[0, 2] -= ox * a[2, 2]
        a[1, 2] -= oy * a[2, 2]
        a[0] /= bx
        a[1] /= by
        return a.reshape(-1)

    w = rw if rw > 0 and rh > 0 else width
    h = rh if rw > 0 and rh > 0 else height
    return window(k, 3), window(p, 4), w // bx, h // by


def _first_attr(obj, *names):
    for n in names:
        if hasattr(obj, n):
            return getattr(obj, n)
    return None


def decode_pointcloud2(msg, topic: str = "", stamp_ns: int = 0) -> np.ndarray:
    """sensor_msgs/PointCloud2 -> (N, 3) float32 x, y, z in the cloud's frame, non-finite points dropped.

    Any field order, offsets, point_step and row_step padding; float32 or float64 x/y/z; big or little
    endian. Vectorised through a structured dtype over the raw buffer (no per-point Python loop).
    """
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in ("x", "y", "z") if n not in fields]
    if missing:
        raise InputError(
            f"{_where(topic, stamp_ns)}: PointCloud2 has no field(s) {', '.join(missing)} "
            f"(fields: {', '.join(fields) or 'none'}); a cloud needs x, y, z")
    endian = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for n in ("x", "y", "z"):
        f = fields[n]
        if int(f.datatype) not in (7, 8):
            raise InputError(
                f"{_where(topic, stamp_ns)}: PointCloud2 field {n} has datatype {int(f.datatype)}; "
                "x, y, z must be float32 (7) or float64 (8)")
        names.append(n)
        formats.append(endian + _POINTFIELD_DTYPES[int(f.datatype)])
        offsets.append(int(f.offset))
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    h, w = int(msg.height), int(msg.width)
    if h * w == 0:
        return np.zeros((0, 3), dtype=np.float32)
    end_field = max(o + np.dtype(fm).itemsize for o, fm in zip(offsets, formats))
    if point_step < end_field:
        raise InputError(
            f"{_where(topic, stamp_ns)}: PointCloud2 point_step {point_step} is smaller than its x/y/z fields "
            f"({end_field} bytes); the message is malformed")
    if row_step == 0 and h == 1:
        row_step = w * point_step
    if row_step < w * point_step:
        raise InputError(
            f"{_where(topic, stamp_ns)}: PointCloud2 row_step {row_step} < width x point_step = {w * point_step}; "
            "the message is malformed")
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    need = (h - 1) * row_step + w * point_step
    if data.size < need:
        raise InputError(
            f"{_where(topic, stamp_ns)}: PointCloud2 data has {data.size} bytes, fewer than the {need} its "
            f"{h}x{w} points at point_step {point_step} need; the message is truncated")
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    pts = np.ndarray(shape=(h, w), dtype=dtype, buffer=data, offset=0, strides=(row_step, point_step))
    xyz = np.empty((h * w, 3), dtype=np.float32)
    for i, n in enumerate(names):
        xyz[:, i] = pts[n].reshape(-1)
    # Per column and np.compress: the same rows as isfinite(xyz).all(axis=1) and boolean indexing, ~10x faster.
    finite = np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2])
    return xyz if finite.all() else np.compress(finite, xyz, axis=0)


def quat_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Quaternion (normalised by scipy) -> 3x3 rotation matrix; all-NaN for a zero or non-finite one.

    NaN instead of an exception: the caller drops non-finite poses and counts them (a recorder that
    wrote an uninitialised orientation should not stop the read).
    """
    q = np.array([qx, qy, qz, qw], dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        return np.full((3, 3), np.nan)
    return Rotation.from_quat(q).as_matrix()


def make_T(R: np.ndarray, t) -> np.ndarray:
    """4x4 homogeneous transform from a rotation (3x3 or its 9 values row-major) and a translation."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def pose_to_matrix(pose) -> np.ndarray:
    """geometry_msgs/Pose -> 4x4 T_parent_child."""
    p, q = pose.position, pose.orientation
    return make_T(quat_to_matrix(q.x, q.y, q.z, q.w), (p.x, p.y, p.z))


def transform_to_matrix(transform) -> np.ndarray:
    """geometry_msgs/Transform -> 4x4 T_parent_child (maps child-frame points into the parent frame)."""
    t, q = transform.translation, transform.rotation
    return make_T(quat_to_matrix(q.x, q.y, q.z, q.w), (t.x, t.y, t.z))


def tf_message_edges(msg) -> list[tuple[int, str, str, np.ndarray]]:
    """tf2_msgs/TFMessage -> [(stamp_ns, parent_frame, child_frame, T_parent_child)]."""
    out = []
    for ts in msg.transforms:
        out.append((time_to_ns(ts.header.stamp), normalize_frame(ts.header.frame_id),
                    normalize_frame(ts.child_frame_id), transform_to_matrix(ts.transform)))
    return out


def odometry_pose(msg) -> tuple[str, str, np.ndarray]:
    """nav_msgs/Odometry -> (world_frame, body_frame, T_world_body)."""
    return normalize_frame(msg.header.frame_id), normalize_frame(msg.child_frame_id), pose_to_matrix(msg.pose.pose)


def pose_stamped_pose(msg) -> tuple[str, np.ndarray]:
    """geometry_msgs/PoseStamped -> (world_frame, T_world_body)."""
    return normalize_frame(msg.header.frame_id), pose_to_matrix(msg.pose)


# WGS84
_A = 6378137.0
_E2 = 6.69437999014e-3


def navsat_variances(msg) -> tuple[float, float, float]:
    """E, N, U position variances (m^2) a NavSatFix reports; NaN where its covariance type is unknown."""
    if int(getattr(msg, "position_covariance_type", 0)) == 0:
        return (math.nan, math.nan, math.nan)
    cov = np.asarray(msg.position_covariance, dtype=np.float64).reshape(-1)
    return (float(cov[0]), float(cov[4]), float(cov[8])) if cov.size == 9 else (math.nan, math.nan, math.nan)


def geodetic_to_ecef(lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
    """WGS84 latitude/longitude/altitude -> (N, 3) ECEF metres."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = _A / np.sqrt(1 - _E2 * np.sin(lat) ** 2)
    return np.stack([(n + alt_m) * np.cos(lat) * np.cos(lon),
                     (n + alt_m) * np.cos(lat) * np.sin(lon),
                     (n * (1 - _E2) + alt_m) * np.sin(lat)], axis=1)


def geodetic_to_local_enu(lat_deg, lon_deg, alt_m) -> np.ndarray:
    """Fixes -> (N, 3) local East-North-Up metres with the origin at the first fix."""
    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    alt = np.asarray(alt_m, dtype=np.float64)
    ecef = geodetic_to_ecef(lat, lon, alt)
    la, lo = math.radians(lat[0]), math.radians(lon[0])
    R_enu_ecef = np.array([
        [-math.sin(lo), math.cos(lo), 0.0],
        [-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)],
        [math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)],
    ])
    return (ecef - ecef[0]) @ R_enu_ecef.T
