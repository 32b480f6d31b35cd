"""Mesh assembly for the simulated town: primitives with per-face material, colour and texture frame.

Every face carries what the sensors need at a hit point: a material id (LiDAR reflectivity, shading
model), an albedo, and for facades a texture frame (wall origin, wall axis, window pattern) so window
and door patterns are computed from the hit point's (u, v) on the wall instead of from extra geometry.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import trimesh

# Material ids (per face). Values index REFLECTIVITY.
SKY = 0
ASPHALT = 1
MARKING = 2
SIDEWALK = 3
GRASS = 4
FACADE = 5
ROOF = 6
CAR = 7
CAR_GLASS = 8
METAL = 9
TRUNK = 10
FOLIAGE = 11
FENCE = 12
PAVING = 13
SIGN = 14

# LiDAR reflectivity in [0, 1] per material (KITTI-like: markings and signs bright, glass dark).
REFLECTIVITY = np.array([0.0, 0.12, 0.75, 0.30, 0.35, 0.40, 0.30, 0.45, 0.05, 0.55, 0.25, 0.30, 0.35, 0.28, 0.95],
                        dtype=np.float32)

# Texture parameters per face (10 floats): wall origin x, y; wall axis x, y (unit, along the facade);
# window period along the wall (m); floor height (m); window width fraction; window height fraction;
# shop front on the ground floor (0/1); top of the wall (m).
TEX_FIELDS = 10


@dataclass
class MeshParts:
    """Triangles with per-face attributes, ready to be concatenated into one ray-cast mesh."""

    vertices: np.ndarray  # (V, 3) float64, world metres
    faces: np.ndarray  # (F, 3) int64
    material: np.ndarray  # (F,) uint8
    albedo: np.ndarray  # (F, 3) float32 linear RGB in [0, 1]
    tex: np.ndarray  # (F, TEX_FIELDS) float32
    group: np.ndarray  # (F,) int32: object id (a building, a car) for per-drive colour jitter

    @staticmethod
    def empty() -> "MeshParts":
        """No triangles."""
        return MeshParts(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.uint8),
                         np.zeros((0, 3), np.float32), np.zeros((0, TEX_FIELDS), np.float32), np.zeros(0, np.int32))

    @staticmethod
    def concatenate(parts: list["MeshParts"]) -> "MeshParts":
        """Concatenate parts, re-indexing faces."""
        parts = [p for p in parts if len(p.faces)]
        if not parts:
            return MeshParts.empty()
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return MeshParts(
            vertices=np.concatenate([p.vertices for p in parts]),
            faces=np.concatenate([p.faces + o for p, o in zip(parts, offsets)]),
            material=np.concatenate([p.material for p in parts]),
            albedo=np.concatenate([p.albedo for p in parts]),
            tex=np.concatenate([p.tex for p in parts]),
            group=np.concatenate([p.group for p in parts]),
        )

    def to_trimesh(self) -> trimesh.Trimesh:
        """A trimesh with faces in the same order as the attribute arrays (no processing/merging)."""
        return trimesh.Trimesh(vertices=self.vertices, faces=self.faces, process=False, validate=False)


class MeshBuilder:
    """Accumulates primitives; ``build()`` returns one :class:`MeshParts`."""

    def __init__(self) -> None:
        self._parts: list[MeshParts] = []

    def add(self, mesh, material: int, albedo, group: int = -1, tex=None,
            face_material: np.ndarray | None = None, face_albedo: np.ndarray | None = None) -> None:
        """Add a trimesh with one material/albedo (or per-face arrays) and an optional texture row."""
        n = len(mesh.faces)
        mat = np.full(n, material, np.uint8) if face_material is None else face_material.astype(np.uint8)
        alb = np.tile(np.asarray(albedo, np.float32), (n, 1)) if face_albedo is None else face_albedo.astype(np.float32)
        t = np.zeros((n, TEX_FIELDS), np.float32) if tex is None else np.asarray(tex, np.float32).reshape(-1, TEX_FIELDS)
        if len(t) == 1 and n > 1:
            t = np.repeat(t, n, axis=0)
        self._parts.append(MeshParts(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64),
                                     mat, alb, t, np.full(n, group, np.int32)))

    def add_parts(self, parts: MeshParts) -> None:
        """Add already-built parts."""
        self._parts.append(parts)

    def build(self) -> MeshParts:
        """All primitives concatenated."""
        return MeshParts.concatenate(self._parts)


@dataclass
class Prim:
    """A small triangle mesh (a box, a cylinder, a crown): vertices and faces, nothing else."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)

    @property
    def triangles_center(self) -> np.ndarray:
        """(F, 3) centroids."""
        return self.vertices[self.faces].mean(axis=1)

    @property
    def face_normals(self) -> np.ndarray:
        """(F, 3) unit normals (right-hand winding)."""
        t = self.vertices[self.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


@functools.lru_cache(maxsize=None)
def _template(kind: str, n: int = 0) -> tuple[np.ndarray, np.ndarray]:
    # trimesh builds (and validates) every primitive; ~1 ms each is most of a town's build time, so each
    # shape is made once as a unit template and then only scaled and moved
    if kind == "box":
        m = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=n)
    else:
        m = trimesh.creation.icosphere(subdivisions=n)
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


def box(center_xy, size_xyz, yaw_rad: float = 0.0, z0: float = 0.0) -> Prim:
    """An axis box of ``size_xyz`` standing on ``z0``, centred at ``center_xy``, rotated by yaw."""
    v, f = _template("box")
    v = v * np.asarray(size_xyz, np.float64)
    c, s_ = np.cos(yaw_rad), np.sin(yaw_rad)
    x = v[:, 0] * c - v[:, 1] * s_ + center_xy[0]
    y = v[:, 0] * s_ + v[:, 1] * c + center_xy[1]
    return Prim(np.stack([x, y, v[:, 2] + z0 + size_xyz[2] / 2.0], axis=1), f)


def quad(corners: np.ndarray) -> Prim:
    """A flat quad from 4 corners (counter-clockwise seen from the normal side)."""
    return Prim(np.asarray(corners, np.float64), np.array([[0, 1, 2], [0, 2, 3]], np.int64))


def ground_rect(x0: float, y0: float, x1: float, y1: float, z: float = 0.0, tile_m: float = 0.0) -> Prim:
    """An upward-facing rectangle at height z, split into tiles of at most ``tile_m`` (0: one quad)."""
    if tile_m <= 0:
        return quad(np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]]))
    nx = max(1, int(np.ceil((x1 - x0) / tile_m)))
    ny = max(1, int(np.ceil((y1 - y0) / tile_m)))
    xs, ys = np.linspace(x0, x1, nx + 1), np.linspace(y0, y1, ny + 1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    a = (i * (ny + 1) + j).ravel()
    b, c, d = a + (ny + 1), a + (ny + 1) + 1, a + 1
    return Prim(v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]))


def cylinder(center_xy, radius: float, height: float, z0: float = 0.0, sections: int = 8) -> Prim:
    """A vertical cylinder standing on z0."""
    v, f = _template("cylinder", sections)
    v = v * np.array([radius, radius, height]) + np.array([center_xy[0], center_xy[1], z0 + height / 2.0])
    return Prim(v, f)


def blob(center_xyz, radii_xyz, rng: np.random.Generator, subdivisions: int = 1) -> Prim:
    """A lumpy ellipsoid (tree crown, bush): an icosphere with seeded radial jitter."""
    v, f = _template("ico", subdivisions)
    v = v * (1.0 + rng.uniform(-0.18, 0.18, (len(v), 1)))
    return Prim(v * np.asarray(radii_xyz) + np.asarray(center_xyz), f)


def rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for (N, 3) rows, without BLAS: a skinny matmul through OpenBLAS's threads costs ~10x more."""
    R = np.asarray(R, v.dtype)
    return v[:, 0:1] * R[:, 0] + v[:, 1:2] * R[:, 1] + v[:, 2:3] * R[:, 2]


def dot3(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (N, 3) rows with a (3,) vector or (N, 3) rows, without BLAS."""
    w = np.asarray(w, v.dtype)
    if w.ndim == 1:
        return v[:, 0] * w[0] + v[:, 1] * w[1] + v[:, 2] * w[2]
    return v[:, 0] * w[:, 0] + v[:, 1] * w[:, 1] + v[:, 2] * w[:, 2]
