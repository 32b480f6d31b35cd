"""Decoders: image encodings with row padding, CompressedImage, CameraInfo K vs k, PointCloud2 layouts."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from fixtures_logs import expected_image, image_msg, store_for
from schemas.errors import InputError
from stages.sources import decode as dec

ROS2 = store_for(False)
ROS1 = store_for(True)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8"])
@pytest.mark.parametrize("pad", [0, 5])
def test_image_encodings_with_row_padding(encoding, pad):
    rgb = expected_image(3, width=7, height=5)
    msg = image_msg(ROS2, False, 10, rgb, encoding, pad)
    bpp = 4 if encoding.endswith("a8") else 3
    assert msg.step == 7 * bpp + pad
    out = dec.decode_image(msg, "/cam", 10)
    assert out.shape == (5, 7, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, rgb)


def test_mono8_replicates_gray():
    rgb = expected_image(1, width=4, height=3)
    out = dec.decode_image(image_msg(ROS2, False, 0, rgb, "mono8", pad=2), "/cam", 0)
    np.testing.assert_array_equal(out, np.repeat(rgb[:, :, :1], 3, axis=2))


def test_image_short_data_names_topic_and_stamp():
    msg = image_msg(ROS2, False, 0, expected_image(0, 6, 4), "rgb8", pad=2)
    msg.data = msg.data[:-3]
    with pytest.raises(InputError, match=r"/cam at stamp 123 ns: image data has 77 bytes, fewer than step x height = 20 x 4 = 80"):
        dec.decode_image(msg, "/cam", 123)


def test_unknown_encoding_lists_supported():
    msg = image_msg(ROS2, False, 0, expected_image(0, 4, 2), "rgb8")
    msg.encoding = "16UC1"
    with pytest.raises(InputError, match=r"unsupported image encoding '16UC1'; supported: rgb8, bgr8, rgba8, bgra8, mono8"):
        dec.decode_image(msg, "/cam", 5)


@pytest.mark.parametrize("fmt", ["png", "jpeg"])
def test_compressed_image(fmt):
    rgb = np.zeros((16, 24, 3), np.uint8)
    rgb[:, :12] = (200, 30, 10)
    rgb[:, 12:] = (10, 60, 220)
    ok, buf = cv2.imencode("." + ("jpg" if fmt == "jpeg" else "png"), rgb[:, :, ::-1])
    assert ok
    Msg = ROS2.types["sensor_msgs/msg/CompressedImage"]
    msg = Msg(header=ROS2.types["std_msgs/msg/Header"](stamp=ROS2.types["builtin_interfaces/msg/Time"](sec=1, nanosec=0),
                                                       frame_id="cam"), format=fmt, data=buf.reshape(-1))
    out = dec.decode_compressed_image(msg, "/cam/compressed", 1)
    assert out.shape == (16, 24, 3)
    tol = 0 if fmt == "png" else 8
    assert np.abs(out[8, 4].astype(int) - (200, 30, 10)).max() <= tol
    assert np.abs(out[8, 20].astype(int) - (10, 60, 220)).max() <= tol
    msg.data = np.frombuffer(b"not an image", np.uint8)
    with pytest.raises(InputError, match=r"/cam/compressed at stamp 1 ns: cannot decode CompressedImage \(format"):
        dec.decode_compressed_image(msg, "/cam/compressed", 1)


def _raw_image(encoding: str, px: np.ndarray, big: bool = False, pad: int = 0):
    """sensor_msgs/Image of the raw (H, W, bytes per pixel) uint8 ``px`` with ``pad`` bytes per row."""
    h, w = px.shape[:2]
    rows = px.reshape(h, -1)
    buf = np.zeros((h, rows.shape[1] + pad), np.uint8)
    buf[:, :rows.shape[1]] = rows
    hdr = ROS2.types["std_msgs/msg/Header"](stamp=ROS2.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="c")
    return ROS2.types["sensor_msgs/msg/Image"](header=hdr, height=h, width=w, encoding=encoding, is_bigendian=int(big),
                                               step=buf.shape[1], data=buf.reshape(-1))


def _sixteen_bits(px8: np.ndarray, big: bool) -> np.ndarray:
    """(H, W, C) 8-bit samples as 16-bit ones (v * 256 + a low byte that must not matter), as bytes."""
    v = px8.astype(np.uint16) * 256 + 77
    return v.astype(">u2" if big else "<u2").view(np.uint8).reshape(*px8.shape[:2], -1)


@pytest.mark.parametrize("big", [False, True])
def test_sixteen_bit_and_opencv_type_encodings(big):
    rgb = expected_image(3, width=8, height=6)
    gray = rgb[:, :, :1]
    cases = {"8UC3": rgb[:, :, ::-1], "8UC1": gray, "8UC4": np.concatenate([rgb[:, :, ::-1], gray], axis=2),
             "rgb16": _sixteen_bits(rgb, big), "bgr16": _sixteen_bits(rgb[:, :, ::-1], big),
             "bgra16": _sixteen_bits(np.concatenate([rgb[:, :, ::-1], gray], axis=2), big),
             "mono16": _sixteen_bits(gray, big)}
    for enc, px in cases.items():
        out = dec.decode_image(_raw_image(enc, px, big, pad=3), "/cam", 1)
        want = np.repeat(gray, 3, axis=2) if px.shape[2] in (1, 2) else rgb
        np.testing.assert_array_equal(out, want, err_msg=enc)


def test_packed_yuv422_in_both_byte_orders():
    import cv2

    # colour pairs (4:2:2 shares one U and V between two pixels): red, blue, green, grey
    rgb = np.repeat(np.array([[[200, 30, 10], [10, 60, 220], [40, 180, 50], [128, 128, 128]]], np.uint8), 2, axis=1)
    rgb = np.repeat(rgb, 3, axis=0)
    yuyv = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_YUY2)  # (H, W, 2): Y0 U, Y1 V
    uyvy = np.ascontiguousarray(yuyv[:, :, ::-1])  # U Y0, V Y1
    a = dec.decode_image(_raw_image("yuv422_yuy2", yuyv, pad=2), "/cam", 1)
    b = dec.decode_image(_raw_image("yuv422", uyvy), "/cam", 1)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a.astype(int) - rgb).max() <= 6  # swapped U and V would turn red into blue


def test_camera_info_ros1_and_ros2_field_names():
    from fixtures_logs import camera_info_msg

    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    for store, ros1 in ((ROS2, False), (ROS1, True)):
        msg = camera_info_msg(store, ros1, 0, K, 640, 480, frame="cam_optical")
        assert hasattr(msg, "K") == ros1 and hasattr(msg, "k") == (not ros1)
        cal = dec.camera_info_to_calibration(msg)
        np.testing.assert_allclose(cal.K, K)
        assert (cal.width, cal.height, cal.frame_id) == (640, 480, "cam_optical")


@pytest.mark.parametrize("ros1", [False, True])
def test_camera_info_with_binning_and_a_region_of_interest(ros1):
    # REP 104: the full-resolution calibration with binning and an ROI; the images are the binned window
    import dataclasses

    from fixtures_logs import camera_info_msg

    store = ROS1 if ros1 else ROS2
    K = np.array([[800.0, 0, 640], [0, 780.0, 360], [0, 0, 1]])
    full = camera_info_msg(store, ros1, 0, K, 1280, 720)
    roi = store.types["sensor_msgs/msg/RegionOfInterest"](x_offset=100, y_offset=60, height=400, width=900,
                                                           do_rectify=False)
    for fields, want_K, size in [
        (dict(binning_x=2, binning_y=2), [[400, 0, 320], [0, 390, 180], [0, 0, 1]], (640, 360)),
        (dict(roi=roi), [[800, 0, 540], [0, 780, 300], [0, 0, 1]], (900, 400)),
        (dict(roi=roi, binning_x=2, binning_y=4), [[400, 0, 270], [0, 195, 75], [0, 0, 1]], (450, 100)),
        (dict(binning_x=1, binning_y=0), K, (1280, 720)),
    ]:
        cal = dec.camera_info_to_calibration(dataclasses.replace(full, **fields), "/cam/image_raw")
        np.testing.assert_allclose(cal.K, want_K)
        assert (cal.width, cal.height) == size and cal.rectification is None
    # with distortion, the binned window is undistorted with the window's own K (normalised coordinates agree)
    D = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    binned = dataclasses.replace(full, binning_x=2, binning_y=2, **{"D" if ros1 else "d": D})
    rect = dec.camera_info_to_calibration(binned, "/cam/image_raw").rectification
    np.testing.assert_allclose(rect.K_raw, [[400, 0, 320], [0, 390, 180], [0, 0, 1]])
    assert (rect.width, rect.height) == (640, 360)
    u = np.array([[[600.0, 300.0]]])
    at_full = cv2.undistortPoints(u * 2, K, D, P=K).reshape(2) / 2
    np.testing.assert_allclose(cv2.undistortPoints(u, rect.K_raw, D, P=rect.K_rect).reshape(2), at_full, atol=1e-9)


def _cloud(fields, point_step, rows, width, height=1, row_step=None, big=False):
    """Build a PointCloud2 from per-point byte rows (bytes of length point_step each)."""
    PF = ROS2.types["sensor_msgs/msg/PointField"]
    PC2 = ROS2.types["sensor_msgs/msg/PointCloud2"]
    row_step = row_step or point_step * width
    buf = bytearray(row_step * height)
    for i, r in enumerate(rows):
        y, x = divmod(i, width)
        buf[y * row_step + x * point_step:y * row_step + x * point_step + point_step] = r
    hdr = ROS2.types["std_msgs/msg/Header"](stamp=ROS2.types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="l")
    return PC2(header=hdr, height=height, width=width,
               fields=[PF(name=n, offset=o, datatype=d, count=1) for n, o, d in fields], is_bigendian=big,
               point_step=point_step, row_step=row_step, data=np.frombuffer(bytes(buf), np.uint8), is_dense=False)


def test_pointcloud2_xyz_not_first_with_padding_and_nans():
    # layout: intensity f32 @0, ring u16 @4, pad, z @8, x @12, y @16, 12 bytes of padding -> point_step 32
    pts = np.array([[1, 2, 3], [4, 5, 6], [np.nan, 1, 1], [7.5, -8.25, 0.125]], np.float32)
    rows = []
    for i, (x, y, z) in enumerate(pts):
        r = bytearray(32)
        r[0:4] = np.float32(0.5 * i).tobytes()
        r[4:6] = np.uint16(i).tobytes()
        r[8:12] = np.float32(z).tobytes()
        r[12:16] = np.float32(x).tobytes()
        r[16:20] = np.float32(y).tobytes()
        rows.append(bytes(r))
    msg = _cloud([("intensity", 0, 7), ("ring", 4, 4), ("z", 8, 7), ("x", 12, 7), ("y", 16, 7)], 32, rows, 2, height=2,
                 row_step=80)
    out = dec.decode_pointcloud2(msg, "/l", 0)
    np.testing.assert_array_equal(out, pts[[0, 1, 3]])
    assert out.dtype == np.float32


def test_pointcloud2_float64_and_big_endian():
    pts = np.array([[1.5, -2.0, 3.25], [100.0, 0.0, -1.0]])
    rows = [np.asarray(p, ">f8").tobytes() + b"\0" * 8 for p in pts]
    msg = _cloud([("x", 0, 8), ("y", 8, 8), ("z", 16, 8)], 32, rows, 2, big=True)
    np.testing.assert_array_equal(dec.decode_pointcloud2(msg, "/l", 0), pts.astype(np.float32))


def test_pointcloud2_all_nan_gives_empty_and_short_data_errors():
    rows = [np.full(3, np.nan, np.float32).tobytes() + b"\0" * 4 for _ in range(3)]
    msg = _cloud([("x", 0, 7), ("y", 4, 7), ("z", 8, 7)], 16, rows, 3)
    assert dec.decode_pointcloud2(msg, "/l", 0).shape == (0, 3)
    msg.data = msg.data[:40]
    with pytest.raises(InputError, match=r"/l at stamp 9 ns: PointCloud2 data has 40 bytes, fewer than the 48"):
        dec.decode_pointcloud2(msg, "/l", 9)
    msg2 = _cloud([("x", 0, 7), ("y", 4, 7)], 16, rows, 3)
    with pytest.raises(InputError, match=r"PointCloud2 has no field\(s\) z \(fields: x, y\)"):
        dec.decode_pointcloud2(msg2, "/l", 0)


def test_header_prefix_parse_ros1_and_cdr():
    msg = image_msg(ROS2, False, 1_500_000_000_123, expected_image(0, 2, 2), frame="cam_front")
    raw = bytes(ROS2.serialize_cdr(msg, "sensor_msgs/msg/Image"))
    assert dec.parse_header_prefix(raw[:64], ros1=False) == (1_500_000_000_123, "cam_front")
    msg1 = image_msg(ROS1, True, 2_000_000_000_007, expected_image(0, 2, 2), frame="/cam1")
    raw1 = bytes(ROS1.serialize_ros1(msg1, "sensor_msgs/msg/Image"))
    assert dec.parse_header_prefix(raw1[:64], ros1=True) == (2_000_000_000_007, "/cam1")


def test_local_enu_from_fixes():
    # 0.001 deg of latitude north ~ 111.2 m; 0.001 deg east at 49 deg ~ 73.1 m
    enu = dec.geodetic_to_local_enu([49.0, 49.001, 49.0], [8.4, 8.4, 8.401], [100.0, 100.0, 101.0])
    np.testing.assert_allclose(enu[0], 0, atol=1e-9)
    assert abs(enu[1, 1] - 111.25) < 0.1 and abs(enu[1, 0]) < 1e-3
    assert abs(enu[2, 0] - 73.18) < 0.1 and abs(enu[2, 2] - 1.0) < 1e-3


@pytest.mark.parametrize("encoding", ["bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8"])
def test_bayer_mosaics_demosaic_to_their_colour(encoding):
    rgb = np.zeros((8, 10, 3), np.uint8)
    rgb[:] = (200, 100, 30)  # a flat colour: every demosaicing method returns it away from the border
    out = dec.decode_image(image_msg(ROS2, False, 0, rgb, encoding, pad=3), "/cam", 0)
    assert out.shape == (8, 10, 3)
    np.testing.assert_array_equal(out[2:-2, 2:-2], rgb[2:-2, 2:-2])
