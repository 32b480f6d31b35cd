"""Every topic that could fill each role (camera, camera_info, lidar, pose), for `modalink inspect`.

:func:`stages.sources.topics.select_roles` picks one topic per role and refuses a log where several fit;
this lists them all, by the same message types, so a user can see the choice and the flag that makes it.
"""
from __future__ import annotations

from stages.sources import topics as tp
from stages.sources.decode import normalize_msgtype
from stages.sources.records import TopicInfo

ROLE_FLAGS = {"camera": "--camera-topic", "camera_info": "--camera-info-topic", "lidar": "--lidar-topic",
              "pose": "--pose-topic"}
CONFIG_KEYS = {"camera": "camera_topic", "camera_info": "camera_info_topic", "lidar": "lidar_topic",
               "pose": "pose_topic"}


def role_candidates(topics: list[TopicInfo]) -> dict[str, list[tuple[str, str]]]:
    """Role -> [(topic, message type)] of the non-empty topics that fit it (pose sources best first)."""
    kinds: dict[str, list[tuple[str, str]]] = {}
    for t in sorted(topics, key=lambda t: t.topic):
        if t.count > 0:
            mt = normalize_msgtype(t.msgtype)
            mt = tp.ALIASES.get(mt, mt)
            if mt == tp.TF and "static" in t.topic:
                continue  # /tf_static holds the calibration, not a trajectory
            kinds.setdefault(mt, []).append((t.topic, mt))
    return {
        "camera": kinds.get(tp.IMAGE, []) + kinds.get(tp.COMPRESSED_IMAGE, []),
        "camera_info": kinds.get(tp.CAMERA_INFO, []),
        "lidar": kinds.get(tp.POINTCLOUD2, []),
        "pose": [c for kind in tp.POSE_PRIORITY for c in kinds.get(kind, [])],
    }


def unresolved_roles(cands: dict[str, list[tuple[str, str]]], source_config) -> list[str]:
    """The roles where several topics fit equally and the config (a ``SourceConfig``) names none.

    Pose sources of different types are not ambiguous (the best type wins); several of the best type are.
    """
    out = []
    camera = getattr(source_config, "camera_topic", None) or (cands["camera"][0][0] if len(cands["camera"]) == 1 else None)
    for role, found in cands.items():
        if getattr(source_config, CONFIG_KEYS[role], None) is not None:
            continue
        if role == "pose" and found:
            found = [c for c in found if c[1] == found[0][1]]
        if role == "camera_info" and camera is not None and camera_info_for(found, camera) is not None:
            continue
        if len(found) > 1:
            out.append(role)
    return out


def camera_info_for(found: list[tuple[str, str]], camera: str) -> str | None:
    """The camera_info topic the reader pairs with ``camera``: the only one, or the only one in its namespace."""
    if len(found) == 1:
        return found[0][0]
    same = [t for t, _ in found if t.startswith(camera.rsplit("/", 1)[0] + "/")]
    return same[0] if len(same) == 1 else None
