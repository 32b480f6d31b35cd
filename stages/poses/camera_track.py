"""Camera frames on a drive's trajectory: the steps that ingest (keyframes) and localize (queries) share.

Both read a ``DriveIndex`` (stages/sources/records.py), take its camera stamps, put each frame on the
pose stream (interpolated body pose times the body->camera extrinsic) and, where asked, keep one frame
per ``spacing_m`` of camera travel. Ingest then also needs LiDAR pairing and calibration; localize needs
neither (a query drive may have no LiDAR and no poses at all).
"""
from __future__ import annotations

import numpy as np

from schemas.errors import InputError
from stages.poses.keyframes import select_keyframes
from stages.poses.trajectory import Trajectory, travelled_m


def camera_stamps_ns(index) -> np.ndarray:
    """(N,) int64 stamps of the log's camera frames; an InputError naming the log when it has none."""
    if not index.camera:
        where = str(index.log_path)
        raise InputError(f"{where}: no camera images on {index.camera_topic or 'any topic'}; check `modalink inspect {where}`")
    return np.asarray([r.stamp_ns for r in index.camera], dtype=np.int64)


def camera_poses(index, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the camera was at ``stamps_ns``: ``(covered, T_world_cam)``.

    ``covered`` (N,) is True where the pose stream spans the stamp; ``T_world_cam`` (N, 4, 4) is the
    interpolated body pose times ``index.T_body_cam`` (identity when the log has none), NaN elsewhere
    (no extrapolation: a pose guessed past the stream's end would put a keyframe where the car never was).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    traj = Trajectory(index.poses.stamps_ns, index.poses.T_world_body, source=index.poses.source)
    covered = traj.covers(stamps)
    T_body_cam = np.eye(4) if index.T_body_cam is None else np.asarray(index.T_body_cam, np.float64)
    T_world_cam = np.full((len(stamps), 4, 4), np.nan)
    if covered.any():
        T_world_cam[covered] = traj.interpolate(stamps[covered]) @ T_body_cam
    return covered, T_world_cam


def spaced_frames(T_world_cam: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """``(indices, travelled_m)``: the first frame, then each >= ``spacing_m`` of camera travel past the
    last one kept (stages/poses/keyframes.py), and the cumulative travel of every frame."""
    travelled = travelled_m(T_world_cam)
    return select_keyframes(travelled, spacing_m), travelled
