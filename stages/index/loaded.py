"""A map version opened for search: manifest, keyframe metadata (no descriptors) and the faiss index.

Besides the index of the stored descriptors, a map offers a *centred* search (``centred=True``): camera
and depth descriptors sit in different regions of the shared space, and each drive's light and weather
shift all of its camera descriptors the same way. Subtracting the map rows' mean from every row and a
query drive's own mean from its queries (each renormalised) removes both shifts and leaves what tells
places apart (stages/index/centred.py). A flat map's centred index is built from its rows on first use; compact
maps have none and are searched uncentred.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.errors import InputError
from schemas.map import IndexSpec, MapManifest
from stages.index.centred import CentredIndex, centred_index
from stages.index.faiss_index import search
from stages.index.layout import open_index, read_rows, read_table, verify_files
from stages.index.locks import ReaderLease
from stages.index.store import read_manifest

_META = ["keyframe_id", "drive", "keyframe_index", "stamp_ns", "x", "y", "z", "qx", "qy", "qz", "qw"]


@dataclass
class LoadedMap:
    """One complete, immutable map version ready for queries."""

    folder: Path
    manifest: MapManifest
    spec: IndexSpec
    index: object  # faiss index
    drive: np.ndarray  # (N,) str
    keyframe_index: np.ndarray  # (N,) int32
    stamp_ns: np.ndarray  # (N,) int64
    pose: np.ndarray  # (N, 7) x, y, z, qx, qy, qz, qw of the view's T_world_cam
    view_yaw_deg: np.ndarray | None = None  # (N,) float32, the view's yaw from the real camera (0 for 1.x maps)
    lease: ReaderLease | None = None  # shared lock on the version while this object lives: prune leaves it

    def __post_init__(self):
        if self.view_yaw_deg is None:
            self.view_yaw_deg = np.zeros(len(self.drive), np.float32)
        self._centred: CentredIndex | None | bool = False  # False: not built yet

    def centred_index(self) -> CentredIndex | None:
        """The index of the rows centred by their mean (built once, on first use); None: a compact map."""
        if self._centred is False:
            self._centred = centred_index(self.index)
        return self._centred

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) keyframe camera positions in the map's world frame."""
        return self.pose[:, :3]

    def search(self, queries: np.ndarray, k: int, centred: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Top-k (scores, ids) of L2-normalised queries; ``centred``: queries centred by their drive's
        mean (:meth:`CentredIndex.queries`), searched against the map's centred rows."""
        return search(self.centred_index().index if centred else self.index, queries, k)


def read_descriptors_meta(path: Path, columns: list[str] | None = None):
    """Read one descriptors Parquet (checked contract); ``columns`` None reads descriptors too."""
    return read_table(path, columns)


def open_map(version_dir: Path, verify: bool = True) -> LoadedMap:
    """Open ``<maps>/<name>/vNNNN`` (files named by the manifest, checked to stay in the folder).

    Args:
        verify: compare the files' sha256 with the manifest's (detects a corrupt or swapped file).
    """
    version_dir = Path(version_dir)
    lease = ReaderLease(version_dir)
    manifest = read_manifest(version_dir)
    where = str(version_dir / "manifest.json")
    if verify:
        verify_files(version_dir, manifest)
    try:
        spec = IndexSpec(**manifest.index)
    except TypeError:
        raise InputError(f"{where}: unreadable index spec {manifest.index!r}; rebuild the map") from None
    index = open_index(version_dir, manifest, spec)
    table = read_rows(version_dir, manifest, _META + ["view_yaw_deg"])
    if table.num_rows != manifest.keyframe_count or index.ntotal != manifest.keyframe_count:
        raise InputError(f"{version_dir}: {table.num_rows} descriptor rows / {index.ntotal} indexed vs {manifest.keyframe_count} in the manifest; rebuild the map")
    cols = table.to_pydict()
    return LoadedMap(
        folder=version_dir, manifest=manifest, spec=spec, index=index,
        drive=np.asarray(cols["drive"], dtype=object), keyframe_index=np.asarray(cols["keyframe_index"], np.int32),
        stamp_ns=np.asarray(cols["stamp_ns"], np.int64),
        pose=np.stack([np.asarray(cols[c], np.float64) for c in ("x", "y", "z", "qx", "qy", "qz", "qw")], axis=1),
        view_yaw_deg=np.asarray(cols["view_yaw_deg"], np.float32) if "view_yaw_deg" in cols else None,
        lease=lease,
    )
