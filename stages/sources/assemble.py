"""Builds a :class:`DriveIndex` from what a ROS-style reader saw in its index pass.

MCAP, ROS 1 and ROS 2 readers feed the same builder: decoded light messages (camera_info, tf, poses,
imu) and the stamps of heavy messages (images, clouds) they did not decode. The builder sorts and
de-duplicates stamps, resolves TF, picks the pose source and the extrinsics, and names what is missing.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.errors import CalibrationError, InputError
from stages.poses.interpolate import PoseInterpolator, sorted_unique_stamps
from stages.sources import decode as dec
from stages.sources import topics as tp
from stages.sources.navsat_smooth import smooth_fix_track
from stages.sources.records import DriveIndex, PoseSamples, SensorRef
from stages.sources.stamp_order import keep_in_order
from stages.sources.tf_tree import TfBuffer


MAX_POSE_SPEED_MPS = 200.0  # faster than any road vehicle: between two samples, a broken pose, not motion
MIN_POSE_JUMP_M = 50.0  # ... over at least this distance (a few samples' jitter at a high rate is not a jump)


def _refuse_teleports(stamps_ns: np.ndarray, T: np.ndarray, where: str) -> None:
    """Refuse a trajectory that jumps: travelled distance (keyframes, every metre after) would be wrong.

    Raises:
        InputError: two consecutive samples more than MIN_POSE_JUMP_M apart at over MAX_POSE_SPEED_MPS.
    """
    if len(stamps_ns) < 2:
        return
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    dt = np.maximum(np.diff(stamps_ns).astype(np.float64) * 1e-9, 1e-9)
    bad = (step > MIN_POSE_JUMP_M) & (step / dt > MAX_POSE_SPEED_MPS)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{where}: the pose jumps {step[i]:.4g} m in {dt[i]:.3f} s at stamp {int(stamps_ns[i + 1])} ns "
                         f"({int(bad.sum())} such jump(s)); the pose source is broken there (a reset or a corrupt "
                         "sample): re-record it or choose another with --pose-topic")


def camera_info_is_calibrated(msg) -> bool:
    """True when a CameraInfo (ROS 1 or 2 field names) has an image size and finite, positive focal lengths."""
    k = getattr(msg, "k", None)
    k = getattr(msg, "K", None) if k is None else k
    try:
        K = np.asarray(k, np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        return False
    return (int(getattr(msg, "width", 0) or 0) > 0 and int(getattr(msg, "height", 0) or 0) > 0
            and bool(np.isfinite(K).all()) and K[0, 0] > 0 and K[1, 1] > 0)


class IndexBuilder:
    """Collects one index pass; ``finish()`` returns the DriveIndex."""

    def __init__(self, log_name: str, roles: tp.Roles) -> None:
        self.log_name = log_name
        self.roles = roles
        self.tf = TfBuffer()
        self.heavy: dict[str, list[SensorRef]] = {}
        self.heavy_frames: dict[str, str] = {}
        self.camera_info = None  # the first CameraInfo with usable intrinsics
        self.uncalibrated_info = None  # the first one without (a driver before its calibration loads)
        self.uncalibrated_infos = 0  # how many came before the usable one
        self.pose_msgs: list[tuple[int, object]] = []
        self.imu_msgs: list[tuple[int, object]] = []
        self.gnss_msgs: list[tuple[int, object]] = []
        self.skipped: dict[str, int] = {}
        self.warnings: list[str] = []
        self.bad_tf: dict[tuple[str, str], tuple[str, int]] = {}  # (parent, child) -> (topic, stamp) of its first non-finite sample
        self.stamp_policy = "error"  # source.backwards_stamps, set by finish()
        self.gnss_sigma_m = 3.0  # source.gnss_sigma_m, set by finish()

    def light_topics(self) -> set[str]:
        """Topics whose messages the reader must decode and pass to :meth:`add_light`."""
        r = self.roles
        out = set(r.tf_topics)
        for t in (r.camera_info, r.pose, r.imu if r.pose_kind == tp.NAVSATFIX else None, r.gnss):
            if t:
                out.add(t)
        return out

    def heavy_topics(self) -> set[str]:
        """Topics whose messages are only stamped in the index pass."""
        return {t for t in (self.roles.camera, self.roles.lidar) if t}

    def add_light(self, topic: str, log_time_ns: int, msg) -> None:
        """Feed one decoded light message (any order)."""
        r = self.roles
        if topic in r.tf_topics:
            static = "static" in topic
            for stamp, parent, child, T in dec.tf_message_edges(msg):
                stamp = stamp if stamp > 0 else log_time_ns
                if not np.isfinite(T).all():  # NaN/inf, or a zero quaternion: never used as a transform
                    self.skipped["tf_non_finite"] = self.skipped.get("tf_non_finite", 0) + 1
                    self.bad_tf.setdefault((parent, child), (topic, stamp))
                    continue
                self.tf.add(parent, child, T, stamp, static=static)
        if topic == r.camera_info and self.camera_info is None:
            if camera_info_is_calibrated(msg):
                self.camera_info = msg
            else:
                self.uncalibrated_infos += 1
                self.uncalibrated_info = self.uncalibrated_info or msg
        if topic == r.pose and r.pose_kind != tp.TF:
            self.pose_msgs.append((dec.header_stamp_ns(msg, log_time_ns), msg))
        if topic == r.imu and r.pose_kind == tp.NAVSATFIX:
            self.imu_msgs.append((dec.header_stamp_ns(msg, log_time_ns), msg))
        if topic == r.gnss:
            self.gnss_msgs.append((dec.header_stamp_ns(msg, log_time_ns), msg))

    def add_heavy(self, topic: str, ordinal: int, stamp_ns: int, handle, frame_id: str | None = None) -> None:
        """Feed the stamp of one heavy message not decoded (``ordinal``: its position in the topic)."""
        self.heavy.setdefault(topic, []).append(SensorRef(topic=topic, index=ordinal, stamp_ns=int(stamp_ns),
                                                          handle=handle))
        if frame_id and topic not in self.heavy_frames:
            self.heavy_frames[topic] = dec.normalize_frame(frame_id)

    # ---- finishing -------------------------------------------------------------------------------

    def _clean_refs(self, topic: str | None, role: str) -> list[SensorRef]:
        refs = self.heavy.get(topic, []) if topic else []
        if not refs:
            return []
        keep = keep_in_order(np.array([r.stamp_ns for r in refs], dtype=np.int64), topic, self.stamp_policy,
                             self.skipped, self.warnings, role)
        return [refs[i] for i in keep]

    def _pose_samples(self, camera_frame: str, first_stamp: int) -> PoseSamples | None:
        r = self.roles
        kind = r.pose_kind
        if kind == tp.ODOMETRY and self.pose_msgs:
            stamps, Ts = [], []
            world = body = ""
            for s, m in self.pose_msgs:
                world, body, T = dec.odometry_pose(m)
                stamps.append(s)
                Ts.append(T)
            return self._clean_poses(stamps, Ts, world, body or self._guess_body(camera_frame), r.pose)
        if kind == tp.POSE_STAMPED and self.pose_msgs:
            stamps, Ts = [], []
            world = ""
            for s, m in self.pose_msgs:
                world, T = dec.pose_stamped_pose(m)
                stamps.append(s)
                Ts.append(T)
            return self._clean_poses(stamps, Ts, world, self._guess_body(camera_frame), r.pose)
        if kind == tp.TF:
            return self._tf_poses(camera_frame)
        if kind == tp.NAVSATFIX and self.pose_msgs:
            return self._navsat_poses()
        return None

    def _guess_body(self, camera_frame: str) -> str:
        """Body frame of a pose source without a child frame: base_link if TF links it, else the top of
        the camera's static chain, else the camera itself."""
        for name in ("base_link", "base_footprint"):
            if self.tf.can_transform(name, camera_frame) and name in self.tf.frames():
                return name
        path = self.tf.path_to_root(camera_frame)
        top = camera_frame
        for child, parent in zip(path, path[1:]):
            if self.tf.is_dynamic(child):
                break
            top = parent
        if top == camera_frame:
            self.warnings.append(f"{self.roles.pose}: no TF links the poses to the camera; "
                                 f"assuming they are the camera's ({camera_frame})")
        return top

    def _tf_poses(self, camera_frame: str) -> PoseSamples | None:
        path = self.tf.path_to_root(camera_frame)
        dyn = [c for c in path[:-1] if self.tf.is_dynamic(c)]
        if not dyn:
            return None
        body = dyn[0]  # lowest dynamic edge above the camera: the moving body
        world = path[-1]
        for child in dyn:  # the TF buffer interpolates these edges; the stamp rule holds for each
            keep_in_order(self.tf.logged_stamps(child), f"/tf {self.tf.parent(child)}->{child}", self.stamp_policy,
                          self.skipped, self.warnings, "pose", what="transform")
        stamps = self.tf.dynamic_stamps(body)
        Ts = self.tf.lookup_many(world, body, stamps)
        return self._clean_poses(list(stamps), list(Ts), world, body, "/tf")

    def _navsat_poses(self) -> PoseSamples:
        stamps, lat, lon, alt, var = [], [], [], [], []
        frame = ""
        bad = 0
        for s, m in self.pose_msgs:
            if int(m.status.status) < 0 or not np.isfinite([m.latitude, m.longitude, m.altitude]).all():
                bad += 1
                continue
            stamps.append(s)
            lat.append(m.latitude)
            lon.append(m.longitude)
            alt.append(m.altitude)
            var.append(dec.navsat_variances(m))
            frame = dec.normalize_frame(m.header.frame_id)
        if bad:
            self.skipped["pose_no_fix"] = bad
            self.warnings.append(f"{self.roles.pose}: {bad} NavSatFix message(s) without a fix dropped")
        order = keep_in_order(np.asarray(stamps, dtype=np.int64), self.roles.pose, self.stamp_policy, self.skipped,
                              self.warnings, "pose", what="pose")
        if len(order) < 2:
            raise InputError(f"{self.log_name}: {self.roles.pose} has {len(order)} valid GPS fix(es); "
                             "at least 2 are needed for a trajectory")
        st = np.asarray(stamps, dtype=np.int64)[order]
        enu = dec.geodetic_to_local_enu(np.asarray(lat)[order], np.asarray(lon)[order], np.asarray(alt)[order])
        # GPS noise would inflate the travelled distance the 5 m rule runs on: smooth the track first,
        # each fix weighted by its reported covariance.
        enu = smooth_fix_track(st, enu, np.asarray(var, dtype=np.float64).reshape(-1, 3)[order], self.gnss_sigma_m)
        if self.imu_msgs:
            imu_st = np.asarray([s for s, _ in self.imu_msgs], dtype=np.int64)
            q = np.asarray([[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w]
                            for _, m in self.imu_msgs])
            keep = sorted_unique_stamps(imu_st)
            T_enu_imu = np.repeat(np.eye(4)[None], keep.size, axis=0)
            T_enu_imu[:, :3, :3] = Rotation.from_quat(q[keep]).as_matrix()
            R = PoseInterpolator(imu_st[keep], T_enu_imu)(st)[:, :3, :3]
            source = f"{self.roles.pose} + {self.roles.imu}"
        else:
            # Heading from motion (REP-103: body x forward, ENU yaw from east, counter-clockwise).
            d = np.diff(enu[:, :2], axis=0)
            yaw = np.arctan2(d[:, 1], d[:, 0])
            yaw = np.concatenate([yaw, yaw[-1:]])
            R = Rotation.from_euler("z", yaw[:, None]).as_matrix()
            source = f"{self.roles.pose} (heading from motion)"
            self.warnings.append(f"{self.roles.pose}: no orientation source (sensor_msgs/Imu); "
                                 "heading taken from the direction of motion")
        Ts = np.repeat(np.eye(4)[None], st.size, axis=0)
        Ts[:, :3, :3] = R
        Ts[:, :3, 3] = enu
        return self._clean_poses(list(st), list(Ts), "enu", frame or "gps", source)

    def _clean_poses(self, stamps, Ts, world: str, body: str, source: str) -> PoseSamples:
        st = np.asarray(stamps, dtype=np.int64)
        T = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
        finite = np.isfinite(T).all(axis=(1, 2))
        if (~finite).any():
            self.skipped["pose_non_finite"] = int((~finite).sum())
            self.warnings.append(f"{source}: {int((~finite).sum())} pose(s) with NaN dropped")
        st, T = st[finite], T[finite]
        keep = keep_in_order(st, source, self.stamp_policy, self.skipped, self.warnings, "pose", what="pose")
        _refuse_teleports(st[keep], T[keep], f"{self.log_name}: {source}")
        return PoseSamples(stamps_ns=st[keep], T_world_body=T[keep], world_frame=world, body_frame=body,
                           source=source)

    def _lookup(self, target: str, source: str, stamp_ns: int) -> np.ndarray:
        try:
            return self.tf.lookup(target, source, stamp_ns)
        except CalibrationError as exc:
            raise CalibrationError(f"{self.log_name}: {exc}{self._bad_tf_note()}") from None

    def _bad_tf_first(self) -> str:
        """'the first <topic> <parent> -> <child> at <stamp> ns' of the TF transforms dropped as non-finite."""
        (parent, child), (topic, stamp) = next(iter(self.bad_tf.items()))
        return f"the first {topic} {parent} -> {child} at {stamp} ns"

    def _bad_tf_note(self) -> str:
        """Why a TF edge may be missing: the transforms dropped as non-finite, if any."""
        if not self.bad_tf:
            return ""
        return (f" ({self.skipped['tf_non_finite']} non-finite TF transform(s) dropped, {self._bad_tf_first()}; "
                "re-record the transform)")

    def finish(self, log_path: Path, drive_id: str, config, need_lidar: bool = True) -> DriveIndex:
        """Resolve everything and return the DriveIndex (raises on what cannot be resolved)."""
        r = self.roles
        self.stamp_policy = getattr(config, "backwards_stamps", "error")
        self.gnss_sigma_m = float(getattr(config, "gnss_sigma_m", self.gnss_sigma_m))
        if self.bad_tf:
            self.warnings.append(f"{self.skipped['tf_non_finite']} TF transform(s) with NaN/inf or a zero rotation "
                                 f"dropped, {self._bad_tf_first()}")
        camera = self._clean_refs(r.camera, "camera")
        if not camera:
            raise InputError(f"{self.log_name}: camera topic {r.camera} has no messages")
        lidar = self._clean_refs(r.lidar, "lidar") if need_lidar else []
        if need_lidar and not lidar:
            raise InputError(f"{self.log_name}: lidar topic {r.lidar} has no messages")

        if self.camera_info is None and self.uncalibrated_info is None:
            raise CalibrationError(
                f"{self.log_name}: no sensor_msgs/CameraInfo for camera {r.camera}; the intrinsics K are "
                "needed: record the camera_info topic (or pass --camera-info-topic)")
        if self.camera_info is not None and self.uncalibrated_infos:
            self.warnings.append(f"{r.camera_info}: the first {self.uncalibrated_infos} CameraInfo message(s) had no "
                                 "usable intrinsics (K zero or a zero image size): the first calibrated one is used")
        info = self.camera_info if self.camera_info is not None else self.uncalibrated_info
        calib = dec.camera_info_to_calibration(info, r.camera or "", f"{self.log_name}: {r.camera_info}",
                                               rectified=getattr(config, "camera_images", "auto") == "rectified")
        if calib.width <= 0 or calib.height <= 0 or not np.isfinite(calib.K).all() or calib.K[0, 0] <= 0:
            raise CalibrationError(
                f"{self.log_name}: {r.camera_info} has no usable intrinsics (K={calib.K.reshape(-1).tolist()}, "
                f"{calib.width}x{calib.height}); record a calibrated camera_info")
        cam_frame = calib.frame_id or self.heavy_frames.get(r.camera, "")
        if not calib.frame_id:
            calib.frame_id = cam_frame
        first = camera[0].stamp_ns

        T_cam_lidar = None
        calib_source = ""
        if need_lidar:
            lidar_frame = self.heavy_frames.get(r.lidar, "")
            if not cam_frame or not lidar_frame:
                raise CalibrationError(
                    f"{self.log_name}: cannot resolve the LiDAR->camera extrinsic: camera frame "
                    f"{cam_frame or '(empty)'}, lidar frame {lidar_frame or '(empty)'}; set header.frame_id")
            T_cam_lidar = self._lookup(cam_frame, lidar_frame, first)
            calib_source = "/tf_static" if self.tf.chain_is_static(cam_frame, lidar_frame) else "/tf"

        poses = self._pose_samples(cam_frame, first)
        if poses is not None and poses.stamps_ns.size == 0 and self.pose_msgs and need_lidar:
            bad = self.skipped.get("pose_non_finite", 0)
            raise InputError(
                f"{self.log_name}: pose topic {r.pose} has {len(self.pose_msgs)} message(s) but no usable pose "
                f"({bad} with a NaN/inf position or a zero or non-finite orientation, the rest dropped by the stamp "
                "rule); re-record the pose source or choose another with --pose-topic")
        if poses is None or poses.stamps_ns.size == 0:
            if need_lidar:
                raise InputError(
                    f"{self.log_name}: no pose source: none of nav_msgs/Odometry, geometry_msgs/PoseStamped, "
                    "a dynamic /tf chain above the camera, or sensor_msgs/NavSatFix; record odometry "
                    "or choose a topic with --pose-topic")
            poses = None
        T_body_cam = None
        if poses is not None:
            if r.pose_kind == tp.NAVSATFIX and not self.tf.can_transform(poses.body_frame, cam_frame):
                guess = self._guess_body(cam_frame)
                self.warnings.append(f"{r.pose}: GPS frame {poses.body_frame!r} is not in TF; assuming the "
                                     f"antenna is at {guess!r}")
                poses.body_frame = guess
            if poses.body_frame == cam_frame:
                T_body_cam = np.eye(4)
            else:
                T_body_cam = self._lookup(poses.body_frame, cam_frame, first)
            wf = getattr(config, "world_frame", None)
            if wf and wf != poses.world_frame:
                T_w = self._lookup(wf, poses.world_frame, first)
                poses.T_world_body = T_w[None] @ poses.T_world_body
                poses.world_frame = wf
        gnss = self._gnss()
        return DriveIndex(
            log_path=Path(log_path), drive_id=drive_id, camera_topic=r.camera, lidar_topic=r.lidar,
            pose_source=poses.source if poses is not None else None, camera=camera, lidar=lidar, poses=poses,
            camera_calibration=calib, T_body_cam=T_body_cam, T_cam_lidar=T_cam_lidar, skipped=dict(self.skipped),
            warnings=list(self.warnings), calibration_source=calib_source, gnss=gnss)

    def _gnss(self):
        """The GNSS fixes (prior), its one warning line counted among the index's warnings."""
        from stages.sources.gnss import navsat_fixes

        if not self.roles.gnss:
            return None
        fixes = navsat_fixes(self.gnss_msgs, self.roles.gnss)
        line = fixes.warning()
        if line and self.roles.gnss != self.roles.pose:  # the pose source already warned about its own fixes
            self.warnings.append(line)
        return fixes


__all__ = ["IndexBuilder"]
