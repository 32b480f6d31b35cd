"""A TF buffer built from /tf_static and /tf: chain resolution and time interpolation of transforms.

Each frame has at most one parent (the TF rule). Static edges hold one transform; dynamic edges hold
time samples, interpolated linearly in translation and by SLERP in rotation (held constant outside the
sampled span). ``lookup(target, source, stamp_ns)`` returns ``T_target_source`` (maps source-frame
points into the target frame).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from schemas.errors import CalibrationError
from stages.poses.interpolate import PoseInterpolator
from stages.sources.stamp_order import stamp_order


@dataclass
class _DynamicEdge:
    parent: str
    stamps: list = field(default_factory=list)
    Ts: list = field(default_factory=list)
    _cache: tuple | None = None

    def freeze(self) -> tuple[np.ndarray, PoseInterpolator]:
        """(kept stamps, their interpolator), built once per set of samples."""
        if self._cache is None:
            st = np.asarray(self.stamps, dtype=np.int64)
            Ts = np.asarray(self.Ts, dtype=np.float64)
            # Log order, minus duplicates and samples stamped before an earlier one (see stamp_order);
            # the pose source built from TF reports them (IndexBuilder._tf_poses).
            keep = stamp_order(st)[0]
            st, Ts = st[keep], Ts[keep]
            self._cache = (st, PoseInterpolator(st, Ts))
        return self._cache


class TfBuffer:
    """Static and dynamic transforms of one log, resolvable along chains at any stamp."""

    def __init__(self) -> None:
        self._static: dict[str, tuple[str, np.ndarray]] = {}
        self._dynamic: dict[str, _DynamicEdge] = {}

    def add(self, parent: str, child: str, T_parent_child: np.ndarray, stamp_ns: int | None = None,
            static: bool = True) -> None:
        """Add one edge; ``static=False`` adds a time sample of a dynamic edge."""
        if static:
            self._static[child] = (parent, np.asarray(T_parent_child, dtype=np.float64))
            return
        edge = self._dynamic.setdefault(child, _DynamicEdge(parent=parent))
        edge.parent = parent
        edge.stamps.append(int(stamp_ns))
        edge.Ts.append(np.asarray(T_parent_child, dtype=np.float64))
        edge._cache = None

    def frames(self) -> list[str]:
        """All frame names known to the buffer, sorted."""
        names = set(self._static) | set(self._dynamic)
        names |= {p for p, _ in self._static.values()} | {e.parent for e in self._dynamic.values()}
        return sorted(names)

    def parent(self, frame: str) -> str | None:
        """The frame's parent, or None for a root / unknown frame (dynamic edges win over static)."""
        if frame in self._dynamic:
            return self._dynamic[frame].parent
        if frame in self._static:
            return self._static[frame][0]
        return None

    def is_dynamic(self, child: str) -> bool:
        """Whether the edge parent(child) -> child comes from /tf (time-varying)."""
        return child in self._dynamic

    def dynamic_stamps(self, child: str) -> np.ndarray:
        """Sorted unique sample stamps of the dynamic edge ending at ``child``."""
        return self._dynamic[child].freeze()[0]

    def logged_stamps(self, child: str) -> np.ndarray:
        """Every stamp of a dynamic edge as the log held them (order and duplicates kept)."""
        return np.asarray(self._dynamic[child].stamps, dtype=np.int64)

    def path_to_root(self, frame: str) -> list[str]:
        """[frame, parent, grandparent, ..., root]."""
        path = [frame]
        seen = {frame}
        while (p := self.parent(path[-1])) is not None:
            if p in seen:  # a cycle would be a broken log; stop rather than spin
                break
            path.append(p)
            seen.add(p)
        return path

    def _edge(self, child: str, stamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4) T_parent_child of the edge ending at ``child`` at each stamp."""
        n = stamps_ns.shape[0]
        if child in self._dynamic:
            return self._dynamic[child].freeze()[1](stamps_ns)
        return np.repeat(self._static[child][1][None], n, axis=0)

    def _chain(self, frame: str, ancestor: str, stamps_ns: np.ndarray) -> np.ndarray:
        """(N, 4, 4) T_ancestor_frame along the parent chain."""
        T = np.repeat(np.eye(4)[None], stamps_ns.shape[0], axis=0)
        cur = frame
        while cur != ancestor:
            T = self._edge(cur, stamps_ns) @ T
            cur = self.parent(cur)
        return T

    def can_transform(self, target: str, source: str) -> bool:
        """Whether a chain links the two frames."""
        if target == source:
            return True
        return bool(set(self.path_to_root(target)) & set(self.path_to_root(source)))

    def chain_is_static(self, target: str, source: str) -> bool:
        """Whether every edge between the two frames comes from /tf_static."""
        pt, ps = self.path_to_root(target), self.path_to_root(source)
        common = next(f for f in ps if f in pt)
        edges = pt[:pt.index(common)] + ps[:ps.index(common)]
        return not any(self.is_dynamic(c) for c in edges)

    def lookup_many(self, target: str, source: str, stamps_ns) -> np.ndarray:
        """(N, 4, 4) T_target_source at each stamp, resolved through the common ancestor.

        Raises:
            CalibrationError: no chain links the frames (names them and the known frames).
        """
        stamps = np.atleast_1d(np.asarray(stamps_ns, dtype=np.int64))
        if target == source:
            return np.repeat(np.eye(4)[None], stamps.shape[0], axis=0)
        pt, ps = self.path_to_root(target), self.path_to_root(source)
        common = next((f for f in ps if f in pt), None)
        if common is None:
            known = ", ".join(self.frames()) or "none"
            raise CalibrationError(
                f"no transform between frames {source!r} and {target!r} in /tf or /tf_static "
                f"(known frames: {known}); publish the extrinsic on /tf_static or choose other topics")
        T_common_source = self._chain(source, common, stamps)
        T_common_target = self._chain(target, common, stamps)
        return np.linalg.inv(T_common_target) @ T_common_source

    def lookup(self, target: str, source: str, stamp_ns: int | None = None) -> np.ndarray:
        """4x4 T_target_source at ``stamp_ns`` (any stamp when the chain is static)."""
        return self.lookup_many(target, source, [0 if stamp_ns is None else stamp_ns])[0]
