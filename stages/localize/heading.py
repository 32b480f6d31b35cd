"""Headings of camera poses about the world's up axis, and the poses columns that report them.

A camera's heading is the direction its optical axis (camera z, the ROS optical frame) points in the
world's horizontal plane: ``atan2(R[1, 2], R[0, 2])`` of ``R = R_world_cam``, in degrees counter-clockwise
from the world x axis seen from above (the up axis is world z, as in every map frame modalink reads:
ENU, odom, KITTI's oxts frame). A map view yawed by ``view_yaw_deg`` from the real camera has heading
``real camera heading + view_yaw_deg`` (positive = turned left), so a match's view pose gives the query's
heading directly, and ``view heading - view_yaw_deg`` is the heading the mapping car drove.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

#: a heading error below this counts as "heading correct"; also the same-direction / opposite split bound
HEADING_CORRECT_DEG = 45.0


def wrap_deg(angle_deg: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-180, 180)."""
    return (np.asarray(angle_deg, np.float64) + 180.0) % 360.0 - 180.0


def angle_between_deg(a_deg: np.ndarray, b_deg: np.ndarray) -> np.ndarray:
    """Absolute wrapped difference of two headings, in [0, 180] (NaN where either is NaN)."""
    return np.abs(wrap_deg(np.asarray(a_deg, np.float64) - np.asarray(b_deg, np.float64)))


def heading_deg(quat_xyzw: np.ndarray) -> np.ndarray:
    """(N,) heading of camera poses given as (N, 4) scalar-last quaternions of ``R_world_cam``.

    Rows with a NaN quaternion give NaN.
    """
    q = np.asarray(quat_xyzw, np.float64).reshape(-1, 4)
    out = np.full(len(q), np.nan)
    ok = np.isfinite(q).all(axis=1) & (np.linalg.norm(q, axis=1) > 0)
    if ok.any():
        axis = Rotation.from_quat(q[ok]).as_matrix()[:, :, 2]  # optical axis in the world frame
        out[ok] = wrap_deg(np.degrees(np.arctan2(axis[:, 1], axis[:, 0])))
    return out


def _nullable(a: np.ndarray) -> list:
    return [None if not np.isfinite(v) else float(v) for v in np.asarray(a, np.float64)]


def heading_columns(pose: np.ndarray, view_yaw_deg: np.ndarray, best: np.ndarray, gt: np.ndarray | None,
                    image_best: np.ndarray | None = None) -> dict[str, list]:
    """The poses 1.2 view and heading columns of one drive's queries (pure: arrays in, columns out).

    Args:
        pose: (N, 7) map rows' view poses (x, y, z, qx, qy, qz, qw); view_yaw_deg: (N,) their views.
        best: (Q,) map row of each query's estimate; image_best: (Q,) of each image's own match, or None
            when the estimate is the image's own (no sequence filter).
        gt: (Q, 7) ground-truth camera poses (rows of NaN where unknown), or None.

    ``gt_heading_to_map_deg`` is the angle between the query's true heading and the heading of the real
    camera (view 0) of the map keyframe nearest to the query's true position: what ``evaluate`` splits
    queries by (same direction, opposite, crossing).
    """
    q = len(best)
    est_heading = heading_deg(pose[best, 3:7]) if q else np.zeros(0)
    cols: dict[str, list] = {"view_yaw_deg": view_yaw_deg[best].astype(np.float32).tolist(),
                             "heading_deg": _nullable(est_heading)}
    gt_heading = heading_deg(gt[:, 3:7]) if gt is not None and q else np.full(q, np.nan)
    cols["gt_heading_deg"] = _nullable(gt_heading)
    cols["heading_error_deg"] = _nullable(angle_between_deg(est_heading, gt_heading))
    cols["gt_heading_to_map_deg"] = _nullable(_heading_to_map(pose, view_yaw_deg, gt, gt_heading))
    if image_best is None:
        cols.update({c: [None] * q for c in ("image_view_yaw_deg", "image_heading_deg", "image_heading_error_deg")})
    else:
        img_heading = heading_deg(pose[image_best, 3:7]) if q else np.zeros(0)
        cols["image_view_yaw_deg"] = view_yaw_deg[image_best].astype(np.float32).tolist()
        cols["image_heading_deg"] = _nullable(img_heading)
        cols["image_heading_error_deg"] = _nullable(angle_between_deg(img_heading, gt_heading))
    return cols


def _heading_to_map(pose: np.ndarray, view_yaw_deg: np.ndarray, gt: np.ndarray | None,
                    gt_heading: np.ndarray) -> np.ndarray:
    """(Q,) angle between each true heading and the nearest map keyframe's real-camera heading (NaN: no gt)."""
    q = len(gt_heading)
    out = np.full(q, np.nan)
    if gt is None or not q or not len(pose):
        return out
    ok = np.isfinite(gt[:, :3]).all(axis=1) & np.isfinite(gt_heading)
    if not ok.any():
        return out
    # the real cameras' rows (view 0) where the map has them; else any view, turned back by its yaw
    real_rows = np.flatnonzero(np.isclose(view_yaw_deg, 0.0))
    rows = real_rows if len(real_rows) else np.arange(len(pose))
    _, near = cKDTree(pose[rows, :3]).query(gt[ok, :3])
    nearest = rows[near]
    real = heading_deg(pose[nearest, 3:7]) - view_yaw_deg[nearest]
    out[ok] = angle_between_deg(gt_heading[ok], real)
    return out
