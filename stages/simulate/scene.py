"""One drive's world for ray casting: static town + that drive's parked cars, on trimesh's embree backend.

Both sensors cast rays against the same :class:`Scene`, so the camera and the LiDAR see exactly the same
geometry. One call of :meth:`Scene.cast` is one vectorised ray batch (an image, a scan, its shadow rays).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from schemas.errors import ModalinkError
from stages.simulate import geometry as g
from stages.simulate.geometry import MeshParts


@dataclass
class Hits:
    """First hits of a ray batch: triangle index (-1 = miss) and distance along the unit ray (inf = miss)."""

    tri: np.ndarray  # (N,) int32 (int64 from the public-API fallback)
    dist_m: np.ndarray  # (N,) float32 metres (embree's precision: ~0.1 mm at 100 m)

    @property
    def hit(self) -> np.ndarray:
        """Mask of rays that hit something."""
        return self.tri >= 0


class Scene:
    """Triangles + per-face attributes + an embree intersector (built once per drive)."""

    def __init__(self, parts: MeshParts):
        if not trimesh.ray.has_embree:
            raise ModalinkError("the simulator needs trimesh's embree backend: pip install embreex")
        self.parts = parts
        self.mesh = parts.to_trimesh()
        self.intersector = RayMeshIntersector(self.mesh)
        self.face_normals = np.asarray(self.mesh.face_normals, np.float64)
        self.face_normals32 = self.face_normals.astype(np.float32)
        self.face_v0 = np.asarray(self.mesh.vertices, np.float64)[np.asarray(self.mesh.faces)[:, 0]]
        self.reflectivity = g.REFLECTIVITY[parts.material]

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        """First hit of each ray; ``origins`` (3,) or (N, 3), ``dirs`` (N, 3) unit vectors, world frame."""
        dirs = np.ascontiguousarray(dirs, np.float32)
        wrap = self._embree
        if wrap is None:  # a trimesh without the wrapper internals: public API, plane distance
            return self._cast_public(origins, dirs)
        o = np.broadcast_to(((np.asarray(origins, np.float64) - wrap.origin) * wrap.scale).astype(np.float32),
                            dirs.shape)
        res = wrap.scene.run(np.ascontiguousarray(o), dirs, output=1)
        tri = np.asarray(res["primID"], np.int32)
        tri[np.asarray(res["geomID"]) < 0] = -1
        dist = np.asarray(res["tfar"], np.float32) * np.float32(1.0 / wrap.scale)
        dist[tri < 0] = np.inf
        return Hits(tri, dist)

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """True where a ray hits anything (shadow rays: embree's any-hit query, ~4x cheaper than first hit)."""
        dirs = np.ascontiguousarray(dirs, np.float32)
        wrap = self._embree
        if wrap is None:
            return self._cast_public(origins, dirs).hit
        o = np.broadcast_to(((np.asarray(origins, np.float64) - wrap.origin) * wrap.scale).astype(np.float32),
                            dirs.shape)
        return np.asarray(wrap.scene.run(np.ascontiguousarray(o), dirs, query="OCCLUDED")) == 0

    @property
    def _embree(self):
        # trimesh's RayMeshIntersector keeps its embreex scene (scaled to a ~100 m box for float32
        # precision) in `_scene`; calling it directly skips a float64 copy, a re-normalisation and a
        # second distance computation per batch (a third of the frame time).
        wrap = getattr(self.intersector, "_scene", None)
        if wrap is None or not all(hasattr(wrap, a) for a in ("scene", "origin", "scale")):
            return None
        return wrap

    def _cast_public(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        o = np.broadcast_to(np.asarray(origins, np.float64), dirs.shape)
        tri = np.asarray(self.intersector.intersects_first(o, dirs), np.int64)
        dist = np.full(len(dirs), np.inf)
        h = tri >= 0
        n = self.face_normals[tri[h]]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.einsum("ij,ij->i", n, self.face_v0[tri[h]] - o[h]) / np.einsum("ij,ij->i", n, dirs[h])
        t[~np.isfinite(t) | (t < 0)] = 0.0
        dist[h] = t
        return Hits(tri, dist)
