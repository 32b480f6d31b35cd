"""A spinning 64-beam LiDAR (HDL-64E-like): +2 to -24.8 deg elevation, one ray batch per scan.

Each return gets Gaussian range noise; returns are dropped at random, beyond the max range, and when
the echo is too weak (dark or glancing surfaces far away, glass). Intensity is the surface reflectivity
times the cosine of incidence, with noise, in [0, 1] (KITTI-like). The whole scan is taken at one pose
(no motion skew; at 10 m/s a 0.1 s sweep would smear the points by up to 1 m).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.simulate.appearance import facade_pattern
from stages.simulate.geometry import CAR_GLASS, FACADE
from stages.simulate.geometry import dot3, rotate
from stages.simulate.scene import Scene


@dataclass(frozen=True)
class LidarModel:
    """Beam layout and return model."""

    beams: int = 64
    elev_max_deg: float = 2.0
    elev_min_deg: float = -24.8
    azimuth_res_deg: float = 0.2
    max_range_m: float = 120.0
    min_range_m: float = 0.9
    range_noise_m: float = 0.02
    dropout: float = 0.02  # random loss probability per return
    min_echo: float = 0.0015  # reflectivity * cos(incidence) / (range / 10 m)^2 below this: no return

    def ray_dirs_lidar(self) -> np.ndarray:
        """Unit directions (columns * beams, 3) in the LiDAR frame (x forward, y left, z up), column-major
        like a Velodyne's firing order: all beams at one azimuth, then the next azimuth."""
        elev = np.radians(np.linspace(self.elev_max_deg, self.elev_min_deg, self.beams))
        n_az = int(round(360.0 / self.azimuth_res_deg))
        az = np.radians(180.0 - np.arange(n_az) * self.azimuth_res_deg)  # starts behind, sweeps clockwise
        A, E = np.meshgrid(az, elev, indexing="ij")
        d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1)
        return d.reshape(-1, 3)


class LidarScanner:
    """Casts scans of a :class:`Scene`."""

    def __init__(self, model: LidarModel, scene: Scene):
        self.model = model
        self.scene = scene
        self._dirs = model.ray_dirs_lidar().astype(np.float32)

    def scan(self, T_world_lidar: np.ndarray, rng: np.random.Generator,
             noise: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) float32 in the LiDAR frame and intensities (N,) float32 of one scan."""
        m = self.model
        dirs_w = rotate(self._dirs, T_world_lidar[:3, :3])
        hits = self.scene.cast(T_world_lidar[:3, 3], dirs_w)
        r = hits.dist_m
        keep = hits.hit & (r >= m.min_range_m) & (r <= m.max_range_m)
        idx = np.flatnonzero(keep)
        tri = hits.tri[idx]
        r = r[idx]
        parts = self.scene.parts
        mat = parts.material[tri]
        glass = mat == CAR_GLASS
        fac = np.flatnonzero(mat == FACADE)  # windows: only facade hits need their world point
        if len(fac):
            p_fac = T_world_lidar[:3, 3].astype(np.float32) + dirs_w[idx[fac]] * r[fac, None]
            glass[fac] = facade_pattern(parts.tex[tri[fac]], p_fac)[0]
        refl = np.where(glass, np.float32(0.05), self.scene.reflectivity[tri])
        cos_inc = np.abs(dot3(self.scene.face_normals32[tri], dirs_w[idx]))
        echo = refl * cos_inc
        ok = echo / np.maximum(r * np.float32(0.1), np.float32(1.0)) ** 2 >= m.min_echo
        if noise:
            n = len(r)
            ok &= rng.random(n, dtype=np.float32) >= m.dropout
            r = r + rng.standard_normal(n, dtype=np.float32) * np.float32(m.range_noise_m)
            intensity = np.clip(echo + rng.standard_normal(n, dtype=np.float32) * np.float32(0.02), 0.0, 1.0)
        else:
            intensity = echo
        pts = self._dirs[idx[ok]] * r[ok, None]
        return pts.astype(np.float32), intensity[ok].astype(np.float32)
