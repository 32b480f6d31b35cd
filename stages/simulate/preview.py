"""A contact sheet for a person: a few camera frames, each beside itself with the LiDAR scan projected on
it and coloured by range, so one can see at a glance that both sensors see the same town."""
from __future__ import annotations

import cv2
import numpy as np

MAX_RANGE_COLOUR_M = 60.0


def project_lidar(xyz_lidar: np.ndarray, T_cam_lidar: np.ndarray, K: np.ndarray, width: int, height: int):
    """Pixel (u, v) int arrays, camera z-depth and LiDAR range of the points that land in the image."""
    p = xyz_lidar.astype(np.float64)
    R, t = T_cam_lidar[:3, :3], T_cam_lidar[:3, 3]
    pc = p[:, 0:1] * R[:, 0] + p[:, 1:2] * R[:, 1] + p[:, 2:3] * R[:, 2] + t
    z = pc[:, 2]
    front = z > 0.3
    uv = np.full((len(p), 2), -1.0)
    uv[front, 0] = K[0, 0] * pc[front, 0] / z[front] + K[0, 2]
    uv[front, 1] = K[1, 1] * pc[front, 1] / z[front] + K[1, 2]
    u = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    v = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    ok = front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    rng = np.linalg.norm(p, axis=1)
    return u[ok], v[ok], z[ok], rng[ok]


def overlay(rgb: np.ndarray, u: np.ndarray, v: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """``rgb`` with the points drawn (2x2 px, far first so near points stay on top), turbo colour by range."""
    from matplotlib import colormaps

    out = (rgb.astype(np.float32) * 0.55).astype(np.uint8)
    order = np.argsort(-range_m, kind="stable")
    col = (colormaps["turbo"](np.clip(range_m[order] / MAX_RANGE_COLOUR_M, 0, 1))[:, :3] * 255).astype(np.uint8)
    h, w = rgb.shape[:2]
    for du in (0, 1):
        for dv in (0, 1):
            uu = np.clip(u[order] + du, 0, w - 1)
            vv = np.clip(v[order] + dv, 0, h - 1)
            out[vv, uu] = col
    return out


def contact_sheet(tiles: list[tuple[np.ndarray, np.ndarray, str]]) -> np.ndarray:
    """Rows of [camera | camera + LiDAR] with a caption each; returns an RGB uint8 image."""
    rows = []
    for rgb, over, caption in tiles:
        row = np.concatenate([rgb, np.full((rgb.shape[0], 4, 3), 255, np.uint8), over], axis=1)
        bar = np.full((22, row.shape[1], 3), 30, np.uint8)
        cv2.putText(bar, caption, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (240, 240, 240), 1, cv2.LINE_AA)
        rows.append(np.concatenate([bar, row], axis=0))
    W = rows[0].shape[1]
    legend = np.full((26, W, 3), 30, np.uint8)
    from matplotlib import colormaps

    x0, x1 = max(1, int(0.16 * W)), max(2, int(0.62 * W))
    ramp = (colormaps["turbo"](np.linspace(0, 1, x1 - x0))[:, :3] * 255).astype(np.uint8)
    legend[6:18, x0:x1] = ramp[None]
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(legend, "0 m", (max(0, x0 - 34), 17), font, 0.45, (240, 240, 240), 1, cv2.LINE_AA)
    cv2.putText(legend, f"{MAX_RANGE_COLOUR_M:.0f}+ m  (LiDAR range)", (x1 + 6, 17), font, 0.45, (240, 240, 240), 1,
                cv2.LINE_AA)
    return np.concatenate(rows + [legend], axis=0)


def encode_png(rgb: np.ndarray) -> bytes:
    """PNG bytes of an RGB image."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:  # pragma: no cover
        raise RuntimeError("png encoding failed")
    return buf.tobytes()
