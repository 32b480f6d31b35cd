"""Pose columns from 4x4 transforms: translation + quaternion (qx, qy, qz, qw), via scipy's Rotation."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def pose_columns(T_world_cam: np.ndarray) -> dict[str, np.ndarray]:
    """(N, 4, 4) ``T_world_cam`` -> columns x, y, z, qx, qy, qz, qw (scalar-last quaternions)."""
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    if len(T) == 0:
        return {c: np.zeros(0) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")}
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # (x, y, z, w)
    return {"x": T[:, 0, 3], "y": T[:, 1, 3], "z": T[:, 2, 3],
            "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3]}
