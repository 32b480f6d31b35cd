"""A small synthetic street scan for the virtual-view tests: walls, ground, a car bonnet inside the ego box."""
import numpy as np

from stages.fov.crop import R_CAM_LIDAR_LEVEL

W, H = 160, 60
K = np.array([[90.0, 0.0, 80.0], [0.0, 90.0, 30.0], [0.0, 0.0, 1.0]])


def camera_T_cam_lidar() -> np.ndarray:
    """A level camera 0.3 m ahead of and 0.2 m below the LiDAR (x forward, y left, z up)."""
    T = np.eye(4)
    T[:3, :3] = R_CAM_LIDAR_LEVEL
    T[:3, 3] = -R_CAM_LIDAR_LEVEL @ np.array([0.3, 0.0, -0.2])
    return T


def street_scan(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(scene points, ego points)`` in the LiDAR frame, float32; the scene has a different wall ahead and behind."""
    rng = np.random.default_rng(seed)
    az = np.radians(np.arange(0, 360, 0.4))
    el = np.radians(np.linspace(2.0, -24.0, 32))
    A, E = np.meshgrid(az, el, indexing="ij")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    # Ground 1.7 m below; walls left/right at 6 m and 9 m; a wall ahead at 25 m, one behind at 12 m.
    t = np.full(len(d), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for plane_t in ((-1.7 / d[:, 2]), (6.0 / d[:, 1]), (-9.0 / d[:, 1]), (25.0 / d[:, 0]), (-12.0 / d[:, 0])):
            t = np.where((plane_t > 0) & (plane_t < t), plane_t, t)
    scene = d[np.isfinite(t)] * t[np.isfinite(t), None] + rng.normal(0, 0.01, (int(np.isfinite(t).sum()), 3))
    scene = scene[np.linalg.norm(scene, axis=1) > 2.5]  # nothing of the scene inside the ego box
    far = np.array([[120.0, 0.0, 0.0], [-100.0, 3.0, 1.0]])  # beyond max_depth_m
    bonnet = np.stack([rng.uniform(0.6, 1.9, 400), rng.uniform(-0.8, 0.8, 400), rng.uniform(-0.6, -0.35, 400)], 1)
    roof = np.stack([rng.uniform(-2.5, -0.5, 400), rng.uniform(-0.9, 0.9, 400), rng.uniform(-0.25, -0.1, 400)], 1)
    return np.concatenate([scene, far]).astype(np.float32), np.concatenate([bonnet, roof]).astype(np.float32)
