"""Raw camera images are rectified into the pinhole the depth images use: a point seen through the
distortion model lands, after rectification, where the pinhole projects it."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from fixtures_logs import CAMERA_INFO_TOPIC, CAMERA_TOPIC, drive_messages, index_log, write_messages_mcap
from schemas.errors import CalibrationError, InputError
from stages.sources.open import open_log
from stages.sources.rectify import plan_rectification, rectified_images

W, H = 320, 200
K = np.array([[160.0, 0, 160], [0, 160.0, 100], [0, 0, 1]])
# camera-frame points spread to the image's edges, where the distortion moves them most
POINTS = np.array([[x, y, 1.0] for x in (-0.85, -0.4, 0.0, 0.45, 0.8) for y in (-0.5, 0.0, 0.45)])


def _dot_image(uv: np.ndarray) -> np.ndarray:
    """A black raw image with a 3x3 white dot at each pixel of ``uv``."""
    img = np.zeros((H, W, 3), np.uint8)
    for u, v in np.rint(uv).astype(int):
        img[v - 1:v + 2, u - 1:u + 2] = 255
    return img


def _dot_centres(img: np.ndarray, near: np.ndarray) -> np.ndarray:
    """Intensity-weighted centre of the bright pixels within 6 px of each expected position."""
    g = img[:, :, 0].astype(np.float64)
    vv, uu = np.mgrid[0:H, 0:W]
    out = []
    for u, v in near:
        sel = (np.abs(uu - u) <= 6) & (np.abs(vv - v) <= 6)
        w = g * sel
        out.append([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()])
    return np.array(out)


def _pinhole(Kp: np.ndarray) -> np.ndarray:
    p = (Kp @ POINTS.T).T
    return p[:, :2] / p[:, 2:]


@pytest.mark.parametrize("model,D", [("plumb_bob", [-0.30, 0.09, 0.001, -0.002, 0.0]),
                                     ("rational_polynomial", [-0.25, 0.07, 0.0, 0.0, 0.0, 0.02, 0.0, 0.0]),
                                     ("equidistant", [0.08, -0.02, 0.005, -0.001])])
def test_a_distorted_point_lands_on_its_pinhole_projection(model, D):
    D = np.array(D)
    if model == "equidistant":
        raw, _ = cv2.fisheye.projectPoints(POINTS.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    else:
        raw, _ = cv2.projectPoints(POINTS, np.zeros(3), np.zeros(3), K, D)
    raw = raw.reshape(-1, 2)
    assert np.abs(raw - _pinhole(K)).max() > 15  # the distortion moves the edge points far
    K_used, rect = plan_rectification(K, D, model, np.eye(3), np.hstack([K, np.zeros((3, 1))]), W, H, "/cam/image_raw", "t")
    np.testing.assert_array_equal(K_used, K)
    out = rect.apply(_dot_image(raw))
    # the dots sit on whole raw pixels: where OpenCV's own point model puts those pixels after rectification
    drawn = np.rint(raw).reshape(-1, 1, 2)
    if model == "equidistant":
        expect = cv2.fisheye.undistortPoints(drawn, K, D, R=np.eye(3), P=K).reshape(-1, 2)
    else:
        expect = cv2.undistortPoints(drawn, K, D, R=np.eye(3), P=K).reshape(-1, 2)
    assert np.abs(expect - _pinhole(K)).max() < 1.0
    np.testing.assert_allclose(_dot_centres(out, expect), expect, atol=0.35)


def test_a_raw_image_goes_into_p_when_p_differs_from_k():
    P = np.hstack([np.array([[120.0, 0, 150], [0, 120.0, 95], [0, 0, 1]]), np.zeros((3, 1))])
    K_used, rect = plan_rectification(K, np.zeros(5), "plumb_bob", np.eye(3), P, W, H, "/cam/image_raw", "t")
    np.testing.assert_array_equal(K_used, P[:, :3])
    out = rect.apply(_dot_image(_pinhole(K)))
    np.testing.assert_allclose(_dot_centres(out, _pinhole(P[:, :3])), _pinhole(P[:, :3]), atol=0.8)


def _rotation(deg_x: float, deg_y: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xy", [deg_x, deg_y], degrees=True).as_matrix()


def test_a_raw_stereo_image_is_undistorted_in_its_own_frame_not_turned_by_r():
    # the depth images are projected in the camera's frame (/tf): a raw image with a stereo R is undistorted
    # into P without R; D = 0 and P = K leave it as read whatever R is (kitti2mcap's rectified images)
    R = _rotation(1.5, -2.0)
    D = np.array([-0.3, 0.09, 0.001, -0.002, 0.0])
    P = np.hstack([K, np.zeros((3, 1))])
    K_used, rect = plan_rectification(K, np.zeros(5), "plumb_bob", R, P, W, H, "/cam/image_raw", "t")
    assert rect is None and np.array_equal(K_used, K)
    raw, _ = cv2.projectPoints(POINTS, np.zeros(3), np.zeros(3), K, D)
    K_used, rect = plan_rectification(K, D, "plumb_bob", R, P, W, H, "/cam/image_raw", "t")
    out = rect.apply(_dot_image(raw.reshape(-1, 2)))
    # where the undistorted camera-frame points lie; turned by R they would be 7-14 px away
    expect = cv2.undistortPoints(np.rint(raw).reshape(-1, 1, 2), K, D, R=np.eye(3), P=K).reshape(-1, 2)
    turned = (K @ R @ POINTS.T).T
    assert np.linalg.norm(turned[:, :2] / turned[:, 2:] - _pinhole(K), axis=1).min() > 6
    np.testing.assert_allclose(_dot_centres(out, expect), expect, atol=0.35)


def test_a_rectified_stereo_image_is_turned_back_into_the_cameras_frame():
    # stereo_image_proc's image_rect sits in the frame R turns the camera's into (x_rect = R x_cam)
    R = _rotation(-1.0, 2.5)
    P = np.hstack([np.array([[150.0, 0, 158], [0, 150.0, 102], [0, 0, 1]]), np.zeros((3, 1))])
    seen = (P[:, :3] @ R @ POINTS.T).T
    K_used, rect = plan_rectification(K, np.zeros(5), "plumb_bob", R, P, W, H, "/cam/left/image_rect", "t")
    np.testing.assert_array_equal(K_used, P[:, :3])
    out = rect.apply(_dot_image(seen[:, :2] / seen[:, 2:]))
    # the dots sit on whole pixels of the rectified image: where their rays lie in the camera's frame
    rays = np.linalg.inv(P[:, :3]) @ np.c_[np.rint(seen[:, :2] / seen[:, 2:]), np.ones(len(seen))].T
    back = (P[:, :3] @ R.T @ rays).T
    expect = back[:, :2] / back[:, 2:]
    assert np.abs(expect - _pinhole(P[:, :3])).max() < 0.8
    np.testing.assert_allclose(_dot_centres(out, expect), expect, atol=0.35)
    assert "turned back" in rect.describe() and "deg by R" in rect.describe()
    with pytest.raises(CalibrationError, match="no image size"):
        plan_rectification(K, None, "", R, P, 0, 0, "/cam/left/image_rect", "t")


def test_what_is_used_as_read():
    P = np.hstack([K * 0.9, np.zeros((3, 1))])
    P[2, 2] = 1.0
    D = np.array([-0.3, 0.1, 0, 0, 0])
    # a rectified topic: its pinhole is P, the images are used as read
    K_used, rect = plan_rectification(K, D, "plumb_bob", np.eye(3), P, W, H, "/cam/image_rect_color", "t")
    assert rect is None and np.array_equal(K_used, P[:, :3])
    # a raw pinhole (D = 0, P = [K | 0]) and a CameraInfo without P or R
    for p in (np.hstack([K, np.zeros((3, 1))]), None, np.zeros(12)):
        K_used, rect = plan_rectification(K, np.zeros(5), "plumb_bob", None, p, W, H, "/cam/image_raw", "t")
        assert rect is None and np.array_equal(K_used, K)
    # zero coefficients of a model OpenCV does not know are no distortion at all
    assert plan_rectification(K, np.zeros(4), "unified", np.eye(3), None, W, H, "/cam/image_raw", "t")[1] is None


def test_models_that_cannot_be_rectified_are_refused():
    with pytest.raises(CalibrationError, match=r"^log.mcap: /cam/info: distortion model 'unified' with non-zero "
                                               r"coefficients cannot be rectified"):
        plan_rectification(K, np.array([0.1, 0, 0, 0]), "unified", None, None, W, H, "/cam/image_raw", "log.mcap: /cam/info")
    with pytest.raises(CalibrationError, match="needs 4 coefficients"):
        plan_rectification(K, np.array([0.1]), "equidistant", None, None, W, H, "/cam/image_raw", "t")


def _with_camera_info(msgs, **fields):
    out = []
    for topic, mt, t, m in msgs:
        if topic == CAMERA_INFO_TOPIC:
            m = dataclasses.replace(m, **fields)
        out.append((topic, mt, t, m))
    return out


def test_a_log_with_a_distorted_camera_is_rectified_when_read(tmp_path):
    msgs = drive_messages(n_frames=6, width=64, height=32)
    plain = index_log(write_messages_mcap(tmp_path / "plain.mcap", msgs))
    assert plain.camera_calibration.rectification is None
    path = write_messages_mcap(tmp_path / "distorted.mcap", _with_camera_info(msgs, d=np.array([-0.3, 0.1, 0, 0, 0])))
    idx = index_log(path)
    rect = idx.camera_calibration.rectification
    assert rect is not None and (rect.width, rect.height) == (64, 32)
    np.testing.assert_array_equal(idx.camera_calibration.K, plain.camera_calibration.K)
    with open_log(path) as log:
        raw = list(log.read_images(idx.camera[:2]))
        got = list(rectified_images(iter(raw), idx.camera_calibration))
    for (_, r), (_, g) in zip(raw, got):
        np.testing.assert_array_equal(g, rect.apply(r))
        assert not np.array_equal(g, r)


def test_an_image_not_the_size_its_camera_info_says_is_refused(tmp_path):
    msgs = _with_camera_info(drive_messages(n_frames=4), width=640, height=480)
    path = write_messages_mcap(tmp_path / "size.mcap", msgs)
    idx = index_log(path)
    with open_log(path) as log, pytest.raises(InputError, match=rf"^{CAMERA_TOPIC}: image at \d+ ns is 16x8 but its "
                                                                 r"CameraInfo says 640x480; the intrinsics do not apply"):
        list(rectified_images(log.read_images(idx.camera[:1]), idx.camera_calibration))


def test_inspect_says_the_images_are_rectified(tmp_path, run_cli):
    msgs = _with_camera_info(drive_messages(n_frames=4), d=np.array([-0.3, 0.1, 0, 0, 0]))
    code, out, err = run_cli("inspect", str(write_messages_mcap(tmp_path / "d.mcap", msgs)))
    assert code == 0, err
    assert "raw images, rectified when read (plumb_bob distortion [-0.3, 0.1, 0.0, 0.0, 0.0])" in out
    assert "--set source.camera_images=rectified" in out


def test_images_said_to_be_rectified_are_used_as_read(tmp_path):
    # a converter that stores the raw camera's D beside rectified images (kitti2bag): the user says so
    msgs = _with_camera_info(drive_messages(n_frames=6, width=64, height=32), d=np.array([-0.3, 0.1, 0, 0, 0]))
    path = write_messages_mcap(tmp_path / "converted.mcap", msgs)
    idx = index_log(path, camera_images="rectified")
    assert idx.camera_calibration.rectification is None
    with open_log(path) as log:
        raw = list(log.read_images(idx.camera[:2]))
        got = list(rectified_images(iter(raw), idx.camera_calibration))
    for (_, r), (_, g) in zip(raw, got):
        np.testing.assert_array_equal(g, r)
    P = np.hstack([K * 0.9, np.zeros((3, 1))])
    P[2, 2] = 1.0
    K_used, rect = plan_rectification(K, np.array([-0.3, 0.1, 0, 0, 0]), "plumb_bob", np.diag([1.0, -1, -1]), P, W, H,
                                      "/cam/image_raw", "t", rectified=True)
    assert rect is None and np.array_equal(K_used, P[:, :3])
