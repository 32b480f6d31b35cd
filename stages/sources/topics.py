"""Topic roles by message type: camera, camera_info, lidar, pose (and tf, imu).

The flags of ``modalink ingest/inspect`` (``--camera-topic`` ...) choose when several topics fit; an
ambiguous choice raises an :class:`InputError` that lists the candidates and the flag to use.
"""
from __future__ import annotations

from dataclasses import dataclass

from schemas.errors import InputError
from stages.sources.decode import COMPRESSED_IMAGE, normalize_msgtype
from stages.sources.foxglove import FOXGLOVE_AS_ROS
from stages.sources.records import TopicInfo

IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TF = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
IMU = "sensor_msgs/msg/Imu"

# old ROS 1 bags publish tf/tfMessage, field-for-field the same as tf2_msgs/TFMessage; Foxglove's schemas
# take the role of their ROS counterparts (stages/sources/foxglove.py gives them its shape)
ALIASES = {"tf/msg/tfMessage": TF, **FOXGLOVE_AS_ROS}
CAMERA_TYPES = (IMAGE, COMPRESSED_IMAGE)
HEAVY_TYPES = (IMAGE, COMPRESSED_IMAGE, POINTCLOUD2)
LIGHT_TYPES = (CAMERA_INFO, TF, ODOMETRY, POSE_STAMPED, NAVSATFIX, IMU)
POSE_PRIORITY = (ODOMETRY, POSE_STAMPED, TF, NAVSATFIX)  # best first


@dataclass(frozen=True)
class Roles:
    """The topics a reader will use. ``pose_kind`` is the message type of the pose source."""

    camera: str
    camera_type: str
    camera_info: str | None
    lidar: str | None
    pose: str | None
    pose_kind: str | None
    tf_topics: tuple[str, ...]
    imu: str | None
    gnss: str | None = None  # NavSatFix topic read as the GNSS prior (whatever the pose source)


def _is_type(msgtype: str, types: str) -> bool:
    """Whether ``msgtype`` is one of the types named in ``types`` ("sensor_msgs/Image or sensor_msgs/...")."""
    short = normalize_msgtype(msgtype).replace("/msg/", "/")
    return any(short == t.strip() for t in types.split(" or "))


def _pick(cands: list[str], chosen: str | None, what: str, flag: str, types: str, all_topics: list[TopicInfo],
          log_name: str, required: bool) -> str | None:
    if chosen is not None:
        if chosen not in cands:
            known = {t.topic: t.msgtype for t in all_topics}
            if chosen in known:
                raise InputError(
                    f"{log_name}: {flag} {chosen} has type {known[chosen]}, not {types}; "
                    f"{what} candidates: {', '.join(cands) or 'none'}")
            raise InputError(
                f"{log_name}: {flag} {chosen} is not in the log; {what} candidates: {', '.join(cands) or 'none'}")
        return chosen
    if len(cands) == 1:
        return cands[0]
    if len(cands) > 1:
        raise InputError(f"{log_name}: several {what} topics: {', '.join(cands)}; choose one with {flag}")
    if required:
        listing = ", ".join(f"{t.topic} ({t.msgtype})" for t in all_topics if t.count > 0) or "none"
        empty = [t.topic for t in all_topics if t.count == 0 and _is_type(t.msgtype, types)]
        if empty:
            raise InputError(f"{log_name}: no {what} messages: {', '.join(empty)} ({types}) has none; "
                             f"record the {what} or pass another topic with {flag}; topics with messages: {listing}")
        raise InputError(f"{log_name}: no {what} topic ({types}) in the log; topics: {listing}")
    return None


def select_roles(topics: list[TopicInfo], config, log_name: str, need_lidar: bool = True,
                 need_pose: bool = True) -> Roles:
    """Choose camera / camera_info / lidar / pose topics by message type and the config's topic flags.

    ``need_pose`` only governs whether a missing pose source is an error here; TF-based poses are
    decided later from the TF content.
    """
    by_type: dict[str, list[str]] = {}
    for t in topics:
        if t.count > 0:
            mt = normalize_msgtype(t.msgtype)
            by_type.setdefault(ALIASES.get(mt, mt), []).append(t.topic)
    for v in by_type.values():
        v.sort()

    cams = by_type.get(IMAGE, []) + by_type.get(COMPRESSED_IMAGE, [])
    camera = _pick(sorted(cams), getattr(config, "camera_topic", None), "camera", "--camera-topic",
                   "sensor_msgs/Image or sensor_msgs/CompressedImage", topics, log_name, True)
    camera_type = IMAGE if camera in by_type.get(IMAGE, []) else COMPRESSED_IMAGE

    infos = by_type.get(CAMERA_INFO, [])
    info_choice = getattr(config, "camera_info_topic", None)
    if info_choice is None and len(infos) > 1:
        # Prefer the camera_info in the camera's namespace (/cam_left/image_raw -> /cam_left/camera_info),
        # the nearest one up: an image_transport topic (/cam_left/image_raw/compressed) is one level deeper
        ns = camera
        while "/" in ns.strip("/"):
            ns = ns.rstrip("/").rsplit("/", 1)[0]
            same = [i for i in infos if i.startswith(ns + "/")]
            if same:
                info_choice = same[0] if len(same) == 1 else None
                break
    camera_info = _pick(infos, info_choice, "camera_info", "--camera-info-topic", "sensor_msgs/CameraInfo",
                        topics, log_name, False)

    lidar = None
    if need_lidar:
        lidar = _pick(by_type.get(POINTCLOUD2, []), getattr(config, "lidar_topic", None), "lidar",
                      "--lidar-topic", "sensor_msgs/PointCloud2", topics, log_name, True)

    tf_topics = tuple(by_type.get(TF, []))
    pose_choice = getattr(config, "pose_topic", None)
    pose = pose_kind = None
    if pose_choice is not None:
        kinds = {t: k for k in POSE_PRIORITY for t in by_type.get(k, []) if not (k == TF and "static" in t)}
        if pose_choice not in kinds:
            cands = sorted(kinds)
            raise InputError(
                f"{log_name}: --pose-topic {pose_choice} is not a pose topic (nav_msgs/Odometry, "
                f"geometry_msgs/PoseStamped, tf2_msgs/TFMessage or sensor_msgs/NavSatFix); candidates: "
                f"{', '.join(cands) or 'none'}")
        pose, pose_kind = pose_choice, kinds[pose_choice]
    else:
        for kind in POSE_PRIORITY:
            cands = by_type.get(kind, [])
            if kind == TF:
                dyn = [c for c in cands if "static" not in c]
                if dyn:
                    pose, pose_kind = dyn[0], TF
                    break
                continue
            if cands:
                pose = _pick(cands, None, "pose", "--pose-topic", kind, topics, log_name, False)
                pose_kind = kind
                break
    imus = by_type.get(IMU, [])
    fixes = by_type.get(NAVSATFIX, [])
    gnss = pose if pose_kind == NAVSATFIX else (fixes[0] if fixes else None)
    return Roles(camera=camera, camera_type=camera_type, camera_info=camera_info, lidar=lidar, pose=pose,
                 pose_kind=pose_kind, tf_topics=tf_topics, imu=imus[0] if imus else None, gnss=gnss)
