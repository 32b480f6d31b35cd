"""A camera-only query drive as a real MCAP (no LiDAR): CameraInfo, TF base_link->camera, odometry, and
images showing known map places (RGB made so an untrained encoder matches them to the places' depth)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.fixtures_logs import (
    CAMERA_INFO_TOPIC, CAMERA_TOPIC, ODOM_TOPIC, T0_NS, T_BASE_CAM, camera_info_msg, image_msg, odometry_msg,
    store_for, tf_msg, transform_stamped, write_messages_mcap,
)
from tests.index.map_fixtures import H, K_TINY, W, depth_as_rgb, place_depth

SPACING_M = 5.0
RATE_HZ = 2.0  # 10 m/s at 2 Hz: one frame per 5 m, frame k at x = 5 k (base_link)


def write_query_mcap(path: Path, places: list[int], world: str = "odom", reverse: bool = False,
                     duplicated: tuple[int, ...] = ()) -> Path:
    """Frame k shows place ``places[k]``; the body is at x = 5 k in ``world``, facing +x.

    ``reverse``: the body drives the other way, from x = 5 (len(places) - 1) down to 0, facing -x (yaw 180 deg).
    ``duplicated``: frames whose image message is recorded twice (a recorder's duplicate).
    """
    store = store_for(False)
    dt = int(1e9 / RATE_HZ)
    msgs = [("/tf_static", "tf2_msgs/msg/TFMessage", T0_NS,
             tf_msg(store, [transform_stamped(store, False, T0_NS, "base_link", "camera", T_BASE_CAM)])),
            (CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo", T0_NS + 1, camera_info_msg(store, False, T0_NS, K_TINY, W, H))]
    for j in range(2 * len(places) + 2):
        s = T0_NS + j * dt // 2
        T = np.eye(4)
        T[0, 3] = SPACING_M * RATE_HZ * (s - T0_NS) * 1e-9
        if reverse:
            T[:2, :2] = [[-1.0, 0.0], [0.0, -1.0]]
            T[0, 3] = SPACING_M * (len(places) - 1) - T[0, 3]
        msgs.append((ODOM_TOPIC, "nav_msgs/msg/Odometry", s + 2, odometry_msg(store, False, s, T, parent=world)))
    for k, p in enumerate(places):
        s = T0_NS + k * dt
        for copy in range(2 if k in duplicated else 1):
            msgs.append((CAMERA_TOPIC, "sensor_msgs/msg/Image", s + 3 + copy,
                         image_msg(store, False, s, depth_as_rgb(place_depth(p)))))
    msgs.sort(key=lambda m: m[2])
    return write_messages_mcap(Path(path), msgs)
