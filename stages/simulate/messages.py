"""ROS messages of a simulated drive, built with rosbags' typestores (ROS 2 Humble or ROS 1 Noetic).

The same builder serves both log formats; only the store (and ROS 1's ``seq`` and upper-case
CameraInfo fields) differ. Serialisation: CDR for MCAP/ROS 2, ROS 1 wire format for .bag.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"


def typestore(ros1: bool):
    """The rosbags typestore for the log format (tf2_msgs registered where the store lacks it)."""
    from rosbags.typesys import Stores, get_typestore, get_types_from_msg

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if TF not in store.fielddefs:
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF))
    return store


class MessageBuilder:
    """Builds the drive's messages for one typestore; ``serialize`` turns one into bytes."""

    def __init__(self, ros1: bool):
        self.ros1 = ros1
        self.store = typestore(ros1)
        self.t = self.store.types
        self._seq: dict[str, int] = {}

    def serialize(self, msg, msgtype: str) -> bytes:
        """Wire bytes (ROS 1 or CDR little-endian)."""
        if self.ros1:
            return bytes(self.store.serialize_ros1(msg, msgtype))
        return bytes(self.store.serialize_cdr(msg, msgtype))

    def header(self, stamp_ns: int, frame_id: str):
        """std_msgs/Header (ROS 1 headers count ``seq`` per frame id)."""
        stamp = self.t["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000),
                                                      nanosec=int(stamp_ns % 1_000_000_000))
        if self.ros1:
            seq = self._seq.get(frame_id, 0)
            self._seq[frame_id] = seq + 1
            return self.t["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)
        return self.t["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def image(self, stamp_ns: int, rgb: np.ndarray, frame_id: str):
        """sensor_msgs/Image, rgb8."""
        h, w, _ = rgb.shape
        return self.t[IMAGE](header=self.header(stamp_ns, frame_id), height=h, width=w, encoding="rgb8",
                             is_bigendian=0, step=3 * w, data=np.ascontiguousarray(rgb).reshape(-1))

    def compressed(self, stamp_ns: int, rgb: np.ndarray, frame_id: str, quality: int = 90):
        """sensor_msgs/CompressedImage, jpeg (cv2; deterministic for the same pixels and quality)."""
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:  # pragma: no cover - cv2 always encodes uint8 RGB
            raise RuntimeError("jpeg encoding failed")
        return self.t[COMPRESSED](header=self.header(stamp_ns, frame_id), format="jpeg",
                                  data=np.asarray(buf, np.uint8).reshape(-1))

    def camera_info(self, stamp_ns: int, K: np.ndarray, width: int, height: int, frame_id: str):
        """sensor_msgs/CameraInfo of a rectified pinhole camera (no distortion, P = [K | 0])."""
        P = np.zeros((3, 4))
        P[:, :3] = K
        kw = {"d": np.zeros(5), "k": np.asarray(K, np.float64).reshape(-1), "r": np.eye(3).reshape(-1),
              "p": P.reshape(-1)}
        if self.ros1:
            kw = {k.upper(): v for k, v in kw.items()}
        roi = self.t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self.t[CAMERA_INFO](header=self.header(stamp_ns, frame_id), height=height, width=width,
                                   distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **kw)

    def cloud(self, stamp_ns: int, xyz: np.ndarray, intensity: np.ndarray, frame_id: str):
        """sensor_msgs/PointCloud2 with x, y, z, intensity float32 (point_step 16), one row, dense."""
        n = len(xyz)
        arr = np.empty((n, 4), np.float32)
        arr[:, :3] = xyz
        arr[:, 3] = intensity
        PF = self.t["sensor_msgs/msg/PointField"]
        fields = [PF(name=nm, offset=4 * i, datatype=PF.FLOAT32 if hasattr(PF, "FLOAT32") else 7, count=1)
                  for i, nm in enumerate(("x", "y", "z", "intensity"))]
        return self.t[POINTCLOUD2](header=self.header(stamp_ns, frame_id), height=1, width=n, fields=fields,
                                   is_bigendian=False, point_step=16, row_step=16 * n,
                                   data=arr.view(np.uint8).reshape(-1), is_dense=True)

    def _pose(self, T: np.ndarray, q: np.ndarray | None = None):
        q = Rotation.from_matrix(T[:3, :3]).as_quat() if q is None else q
        return self.t["geometry_msgs/msg/Pose"](
            position=self.t["geometry_msgs/msg/Point"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            orientation=self.t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))

    def odometry(self, stamp_ns: int, T_parent_child: np.ndarray, v_body: np.ndarray, w_body: np.ndarray,
                 parent: str, child: str, quat_xyzw: np.ndarray | None = None):
        """nav_msgs/Odometry: pose T_parent_child, twist in the child frame (ground truth, tiny covariance).

        ``quat_xyzw``: the rotation's quaternion when the caller has it (a drive's poses are converted in
        one batch: scipy's per-matrix call costs more than building the message)."""
        V = self.t["geometry_msgs/msg/Vector3"]
        twist = self.t["geometry_msgs/msg/Twist"](linear=V(x=float(v_body[0]), y=float(v_body[1]), z=float(v_body[2])),
                                                  angular=V(x=float(w_body[0]), y=float(w_body[1]), z=float(w_body[2])))
        cov = np.diag([1e-4] * 6).reshape(-1)
        return self.t[ODOMETRY](
            header=self.header(stamp_ns, parent), child_frame_id=child,
            pose=self.t["geometry_msgs/msg/PoseWithCovariance"](pose=self._pose(T_parent_child, quat_xyzw), covariance=cov),
            twist=self.t["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))

    def transform(self, stamp_ns: int, parent: str, child: str, T_parent_child: np.ndarray,
                  quat_xyzw: np.ndarray | None = None):
        """geometry_msgs/TransformStamped of ``T_parent_child`` (maps child points into parent)."""
        q = Rotation.from_matrix(T_parent_child[:3, :3]).as_quat() if quat_xyzw is None else quat_xyzw
        T = T_parent_child
        return self.t["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp_ns, parent), child_frame_id=child,
            transform=self.t["geometry_msgs/msg/Transform"](
                translation=self.t["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                rotation=self.t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))

    def tf(self, transforms: list):
        """tf2_msgs/TFMessage."""
        return self.t[TF](transforms=transforms)

    def navsat(self, stamp_ns: int, lat_deg: float, lon_deg: float, alt_m: float, sigma_m: float, frame_id: str):
        """sensor_msgs/NavSatFix with a diagonal covariance of ``sigma_m``."""
        status = self.t["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
        cov = np.diag([sigma_m ** 2, sigma_m ** 2, (2 * sigma_m) ** 2]).reshape(-1)
        return self.t[NAVSATFIX](header=self.header(stamp_ns, frame_id), status=status, latitude=float(lat_deg),
                                 longitude=float(lon_deg), altitude=float(alt_m), position_covariance=cov,
                                 position_covariance_type=2)
