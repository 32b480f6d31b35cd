"""Raw camera images into the pinhole model the depth images are projected with.

A ROS CameraInfo describes the *raw* camera: intrinsics ``K``, distortion ``D`` (``distortion_model``),
rectification rotation ``R`` and the projection ``P`` of the rectified image (``image_proc``'s
``image_rect``). modalink projects LiDAR points through a pinhole camera, so a camera image and its
depth image agree only when the image is rectified:

- a topic named ``*rect*`` is already rectified: its pinhole is ``P[:3, :3]``; nothing is remapped
  unless ``R`` is a rotation (a stereo camera's), see below;
- a raw topic whose ``D`` is zero and ``P[:3, :3]`` equal to ``K`` (or unset) is a pinhole already
  (``K``): nothing is remapped (the simulator's, most rectified-at-source drivers', and converters such
  as kitti2mcap that put rectified images with KITTI's ``R_rect`` on ``image_raw``);
- any other raw topic is undistorted here, image by image, with OpenCV's maps from ``(K, D)`` to
  ``P[:3, :3]`` (``K`` when ``P`` is unset): ``plumb_bob`` / ``rational_polynomial`` through
  ``cv2.initUndistortRectifyMap``, ``equidistant`` (fisheye) through ``cv2.fisheye``. Other models with a
  non-zero ``D`` are refused: a depth image in the wrong camera model would be silently wrong.

The LiDAR points are projected in the camera's own frame (the CameraInfo's ``frame_id`` through /tf),
so every image is brought into that frame, never into a stereo pair's rotated one: a raw image is
undistorted without ``R``, and a rectified stereo image (``R`` not the identity, the frame ``R`` turns
the camera's into) is turned back by ``R``'s inverse.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas.errors import CalibrationError, InputError

PINHOLE_MODELS = ("plumb_bob", "rational_polynomial", "")
FISHEYE_MODELS = ("equidistant", "fisheye", "kannala_brandt")


@dataclass
class Rectification:
    """Per-image remap of raw images (``width`` x ``height``) into the pinhole ``K_rect``."""

    K_raw: np.ndarray  # (3, 3)
    D: np.ndarray  # distortion coefficients, the model's order
    model: str
    R: np.ndarray  # (3, 3) rectification rotation
    K_rect: np.ndarray  # (3, 3) the pinhole the rectified image follows
    width: int
    height: int
    _maps: tuple | None = field(default=None, repr=False)

    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV's (map1, map2) for ``cv2.remap``, built once."""
        if self._maps is None:
            import cv2

            size = (self.width, self.height)
            if self.model in FISHEYE_MODELS:
                self._maps = cv2.fisheye.initUndistortRectifyMap(self.K_raw, self.D[:4], self.R, self.K_rect, size, cv2.CV_16SC2)
            else:
                self._maps = cv2.initUndistortRectifyMap(self.K_raw, self.D, self.R, self.K_rect, size, cv2.CV_16SC2)
        return self._maps

    def describe(self) -> str:
        """What the remap does, in words (``inspect`` prints it)."""
        if not self.D.size and not np.allclose(self.R, np.eye(3), atol=1e-9):
            angle = np.degrees(np.arccos(np.clip((np.trace(self.R) - 1.0) / 2.0, -1.0, 1.0)))
            return f"rectified stereo images, turned back {angle:.2f} deg by R into the camera's frame when read"
        return (f"raw images, rectified when read ({self.model or 'plumb_bob'} distortion "
                f"{np.round(self.D, 5).tolist()}) into the pinhole K below (images rectified already beside a raw "
                "calibration, as some converters write: --set source.camera_images=rectified)")

    def apply(self, rgb: np.ndarray) -> np.ndarray:
        """The rectified (H, W, 3) uint8 image of a raw one (bilinear; pixels from outside the raw image black)."""
        import cv2

        m1, m2 = self.maps()
        return cv2.remap(rgb, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def plan_rectification(K: np.ndarray, D: np.ndarray | None, model: str, R: np.ndarray | None, P: np.ndarray | None,
                       width: int, height: int, topic: str, where: str,
                       rectified: bool = False) -> tuple[np.ndarray, Rectification | None]:
    """(pinhole K of the images as used, the remap for raw images or None) from a CameraInfo's fields.

    ``rectified``: the images are used as read in ``P[:3, :3]`` whatever ``topic``, ``D`` and ``R`` say.

    Raises:
        CalibrationError: a distortion model OpenCV cannot rectify with a non-zero ``D``, or a camera
            that must be rectified without its image size.
    """
    K = np.asarray(K, np.float64).reshape(3, 3)
    P3 = None
    if P is not None:
        Pm = np.asarray(P, np.float64).reshape(3, 4)
        if Pm[0, 0] > 0 and Pm[1, 1] > 0:
            P3 = Pm[:, :3].copy()
    R = np.eye(3) if R is None or not np.any(R) else np.asarray(R, np.float64).reshape(3, 3)
    if rectified:  # the user's word: used as read, in the frame /tf gives the camera
        return (P3 if P3 is not None else K), None
    if "rect" in topic.lower():
        K_used = P3 if P3 is not None else K
        if np.allclose(R, np.eye(3), atol=1e-9):
            return K_used, None
        if width <= 0 or height <= 0:
            raise CalibrationError(f"{where}: CameraInfo has no image size ({width}x{height}) and its rectified images "
                                   "must be turned back by R into the camera's frame; record a complete CameraInfo")
        # x_rect = R x_cam: a camera-frame pixel's ray, turned by R, is where the rectified image holds it
        return K_used, Rectification(K_raw=K_used, D=np.zeros(0), model="", R=R.T, K_rect=K_used,
                                     width=int(width), height=int(height))
    D = np.zeros(0) if D is None else np.asarray(D, np.float64).reshape(-1)
    K_rect = P3 if P3 is not None else K
    model = (model or "").strip().lower()
    if not np.any(D) and np.allclose(K_rect, K, rtol=1e-9, atol=1e-9):
        return K, None
    if np.any(D) and model not in PINHOLE_MODELS + FISHEYE_MODELS:
        raise CalibrationError(
            f"{where}: distortion model {model!r} with non-zero coefficients cannot be rectified (supported: plumb_bob, "
            f"rational_polynomial, equidistant); record rectified images (image_proc's image_rect) and pass --camera-topic")
    if model in FISHEYE_MODELS and len(D) < 4:
        raise CalibrationError(f"{where}: distortion model {model!r} needs 4 coefficients, CameraInfo has {len(D)}")
    if width <= 0 or height <= 0:
        raise CalibrationError(f"{where}: CameraInfo has no image size ({width}x{height}) and its images must be "
                               "rectified; record a complete CameraInfo")
    # R is not applied: the depth images are projected in the camera's own frame, not a stereo pair's
    return K_rect, Rectification(K_raw=K, D=D, model=model, R=np.eye(3), K_rect=K_rect, width=int(width),
                                 height=int(height))


def rectified_images(images, calib, where: str = ""):
    """``(ref, rgb)`` pairs with each image checked against the calibration's size and rectified when its
    calibration says so (``calib.rectification``).

    Raises:
        InputError: an image whose size is not the CameraInfo's (K would not apply to it).
    """
    rect = getattr(calib, "rectification", None)
    w, h = int(getattr(calib, "width", 0) or 0), int(getattr(calib, "height", 0) or 0)
    for ref, rgb in images:
        if w > 0 and h > 0 and rgb.shape[:2] != (h, w):
            raise InputError(
                f"{where or ref.topic}: image at {ref.stamp_ns} ns is {rgb.shape[1]}x{rgb.shape[0]} but its CameraInfo "
                f"says {w}x{h}; the intrinsics do not apply to it (a binned or cropped stream needs its own CameraInfo)")
        yield ref, (rect.apply(rgb) if rect is not None else rgb)
