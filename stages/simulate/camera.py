"""Pinhole RGB camera rendered by ray casting: sun + sky shading with cast shadows, haze, exposure, noise.

Default resolution is about half KITTI's 1242x375 with KITTI-like intrinsics scaled (fx = fy ~ 360).
The camera frame is the ROS optical frame: z forward, x right, y down.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.simulate.appearance import Lighting, surface
from stages.simulate.geometry import dot3, rotate
from stages.simulate.scene import Scene

DEFAULT_WIDTH = 621
DEFAULT_HEIGHT = 188
FX_PER_WIDTH = 360.0 / 621.0  # KITTI's fx (721 px) / width (1242 px), kept when the size changes
MAX_VIEW_M = 2000.0


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics and image size."""

    width: int = DEFAULT_WIDTH
    height: int = DEFAULT_HEIGHT

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics: fx = fy = 0.58 * width, principal point at the image centre."""
        f = FX_PER_WIDTH * self.width
        return np.array([[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]])

    def ray_dirs_cam(self) -> np.ndarray:
        """Unit ray directions (H*W, 3) in the camera frame, row-major pixel order."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
        d = pix @ np.linalg.inv(self.K).T
        return d / np.linalg.norm(d, axis=1, keepdims=True)


class CameraRenderer:
    """Renders RGB (and, for tests, per-pixel z-depth) of a :class:`Scene` from camera poses."""

    def __init__(self, model: CameraModel, scene: Scene, lighting: Lighting, shadows: bool = True):
        self.model = model
        self.scene = scene
        self.lighting = lighting
        self.shadows = shadows
        self._dirs_cam = model.ray_dirs_cam().astype(np.float32)
        self._vignette = self._vignetting()
        bank = np.random.default_rng(int(lighting.noise_sigma * 1e6))
        self._noise = bank.standard_normal(2 * model.width * model.height * 3, np.float32) * np.float32(lighting.noise_sigma)

    def _vignetting(self) -> np.ndarray:
        d = self._dirs_cam
        cos4 = (d[:, 2] ** 4).astype(np.float32)  # natural cos^4 fall-off, softened
        return (0.55 + 0.45 * cos4 / cos4.max())[:, None]

    def cast(self, T_world_cam: np.ndarray):
        """Ray-cast every pixel; returns (world dirs (N, 3) float32, hits)."""
        dirs = rotate(self._dirs_cam, T_world_cam[:3, :3])
        return dirs, self.scene.cast(T_world_cam[:3, 3], dirs)

    def depth(self, T_world_cam: np.ndarray) -> np.ndarray:
        """Per-pixel z-depth (H, W) in metres along the optical axis; inf where the ray sees sky."""
        _dirs, hits = self.cast(T_world_cam)
        z = hits.dist_m * self._dirs_cam[:, 2]
        return z.reshape(self.model.height, self.model.width)

    def render(self, T_world_cam: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """RGB image (H, W, 3) uint8 seen from ``T_world_cam`` (maps camera points into the world)."""
        L = self.lighting
        parts = self.scene.parts
        dirs, hits = self.cast(T_world_cam)
        hit = hits.hit & (hits.dist_m < MAX_VIEW_M)
        h = np.flatnonzero(hit)
        sun = L.sun_dir.astype(np.float32)
        horizon = L.sky_horizon.astype(np.float32)
        rgb = np.empty((len(dirs), 3), np.float32)
        miss = np.flatnonzero(~hit)
        if len(miss):  # sky: horizon-to-zenith gradient and a sun glow
            d = dirs[miss]
            up = np.sqrt(np.clip(d[:, 2], 0.0, 1.0))[:, None]
            glow = np.clip(dot3(d, sun), 0.0, 1.0)[:, None] ** 64
            rgb[miss] = horizon + (L.sky_zenith - L.sky_horizon).astype(np.float32) * up \
                + (0.6 / 2.6) * L.sun_rgb.astype(np.float32) * glow
        if len(h):
            tri = hits.tri[h]
            dist = hits.dist_m[h].astype(np.float32)
            dh = dirs[h]
            p = T_world_cam[:3, 3].astype(np.float32) + dh * dist[:, None]
            n = self.scene.face_normals32[tri]
            n[dot3(n, dh) > 0] *= -1.0  # two-sided: face the camera
            albedo, glass = surface(parts, tri, p)
            grp = parts.group[tri]
            obj = np.flatnonzero(grp >= 0)
            albedo[obj] *= L.group_gain[grp[obj]]  # per-drive repaint / dirt of buildings and cars
            ndl = np.clip(dot3(n, sun), 0.0, 1.0)
            if self.shadows:  # shadow rays towards the sun from every sunlit hit
                lit = np.flatnonzero(ndl > 0)
                ndl[lit[self.scene.occluded(p[lit] + n[lit] * 0.02, np.broadcast_to(sun, (len(lit), 3)))]] = 0.0
            sky_vis = 0.55 + 0.45 * n[:, 2]  # upward faces see more sky
            light = ndl[:, None] * L.sun_rgb.astype(np.float32) + sky_vis[:, None] * L.ambient_rgb.astype(np.float32)
            col = albedo * light
            col[glass] = col[glass] * 0.8 + 0.14 * horizon  # glass reflects the sky a little
            haze = (1.0 - np.exp(-dist / L.haze_m))[:, None]
            rgb[h] = col + (horizon - col) * haze
        rgb *= (L.exposure * L.white_balance).astype(np.float32) * self._vignette
        rgb /= 1.0 + 0.25 * rgb  # soft shoulder instead of hard clipping
        np.clip(rgb, 0.0, 1.0, out=rgb)
        img = (np.sqrt(rgb) * 255.0).reshape(self.model.height, self.model.width, 3)  # gamma ~ 1/2
        img = cv2.GaussianBlur(img, (3, 3), 0.6)  # lens blur: one ray per pixel would alias
        # sensor noise: a window into a per-drive noise bank at a random offset (drawing 350k normals per
        # frame would cost as much as shading)
        start = int(rng.integers(0, self._noise.size - img.size))
        img += self._noise[start:start + img.size].reshape(img.shape)
        img += 0.5
        return np.clip(img, 0, 255, out=img).astype(np.uint8)
