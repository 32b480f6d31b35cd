"""Incremental map versions: copy the descriptor rows of unchanged drives, encode only new or changed ones.

A drive's rows are reusable from the version a build starts from (its *parent*, what CURRENT named) when
the drive's *reuse key* is unchanged: sha256 over the model checksum, the drive's shard-set manifest hash
and the render request (everything that decides how its rows are made: FoV, view yaws, batch size...).
A reused drive's rows file is the parent's (a hard link, :mod:`stages.index.version_writer`); from a
pre-3.0 parent its rows are read here (:meth:`Reuse._read_drive`) and copied, every column as stored.

Rows are always laid out drive by drive in name order, and each new drive is encoded in batches of its
own keyframes only, so a batch never spans two drives: an incremental version and a full rebuild of the
same inputs hold the same descriptor bytes.

The compact index's trained parts (PCA, IVF centroids) are kept from the parent while the map is within
:data:`RETRAIN_GROWTH_FACTOR` of the size they were trained at (same model, same structure); the
manifest records which version trained them. Beyond that, or on request, they are trained afresh.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import InputError
from schemas.map import DESCRIPTORS_NAME, INDEX_NAME, IndexSpec, MapManifest, check_member_name
from stages.index.faiss_index import load_index
from stages.index.locks import ReaderLease

RETRAIN_GROWTH_FACTOR = 2.0  # retrain PCA / IVF once the map is 2x (or 1/2) the size they were trained at
REUSE_KEY_VERSION = 1
COPY_ROWS = 4096  # rows copied from a pre-3.0 parent are written in row groups of up to about this many rows


def drive_reuse_key(model_checksum: str, shard_set_sha256: str, render: dict[str, Any]) -> str:
    """sha256 over everything one drive's descriptor rows depend on."""
    doc = {"v": REUSE_KEY_VERSION, "model": model_checksum, "shards": shard_set_sha256, "render": render}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


@dataclass
class Reuse:
    """What a new version takes from its parent: which drives' rows, and the parent itself."""

    parent_dir: Path | None = None
    parent: MapManifest | None = None
    drives: set[str] = field(default_factory=set)  # drives whose rows are copied
    lease: ReaderLease | None = None  # keeps the parent from being pruned while we read it
    _ranges: dict[str, tuple[int, int]] = field(default_factory=dict)
    _pf: Any = None
    _starts: Any = None

    def _read_drive(self, drive: str) -> Iterator[pa.Table]:
        """A pre-3.0 parent's rows of ``drive`` in stored order, one parent row group (or part of one) at a time."""
        if self._pf is None:  # footer, row-group starts and drive ranges read once per build
            self._pf = pq.ParquetFile(self.parent_dir / self.parent.files.get("descriptors", DESCRIPTORS_NAME))
            sizes = [self._pf.metadata.row_group(g).num_rows for g in range(self._pf.num_row_groups)]
            self._starts = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
            names = np.asarray(self._pf.read(columns=["drive"]).column("drive").to_pylist(), dtype=object)
            cut = np.flatnonzero(names[1:] != names[:-1]) + 1
            for lo, hi in zip(np.concatenate([[0], cut]), np.concatenate([cut, [len(names)]])):
                if names[lo] in self._ranges:
                    raise InputError(f"{self.parent_dir}: rows of drive {names[lo]} are not contiguous; the map is corrupt, rebuild it (--rebuild)")
                self._ranges[names[lo]] = (int(lo), int(hi))
        lo, hi = self._ranges[drive]
        first = int(np.searchsorted(self._starts, lo, side="right")) - 1
        pending: list[pa.Table] = []
        for g in range(first, self._pf.num_row_groups):
            start, n = int(self._starts[g]), int(self._starts[g + 1] - self._starts[g])
            if start >= hi:
                break
            a, b = max(lo, start), min(hi, start + n)
            if a < b:
                pending.append(self._pf.read_row_group(g).slice(a - start, b - a))
            if sum(t.num_rows for t in pending) >= COPY_ROWS:  # few large row groups: writing is per group
                yield pa.concat_tables(pending)
                pending = []
        if pending:
            yield pa.concat_tables(pending)

    def close(self) -> None:
        """Release the reader lease on the parent."""
        if self.lease is not None:
            self.lease.close()


def plan_reuse(parent_dir: Path | None, parent: MapManifest | None, keys: dict[str, str], *, enabled: bool = True) -> Reuse:
    """The drives whose rows can be copied from ``parent``: same reuse key (recorded since map 2.1)."""
    if parent_dir is None or parent is None or not enabled:
        return Reuse()
    lease = ReaderLease(parent_dir)
    old = getattr(parent, "drive_reuse_keys", None) or {}
    same = {d for d, k in keys.items() if old.get(d) == k and d in parent.drives}
    return Reuse(parent_dir=Path(parent_dir), parent=parent, drives=same, lease=lease)


@dataclass
class TrainedIndex:
    """The compact index's trained parts a new version uses, and where they come from."""

    spec: IndexSpec
    index: Any | None  # parent's index (emptied) to refill, or None: train afresh
    trained_by: str  # version that trained them ('' = this version)
    trained_keyframes: int  # map rows when they were trained


def plan_trained_index(spec: IndexSpec, n_rows: int, model_checksum: str, reuse: Reuse, retrain: bool) -> TrainedIndex:
    """Keep the parent's PCA / IVF when valid (same model, request and structure, growth < 2x), else retrain."""
    fresh = TrainedIndex(spec, None, "", n_rows)
    p = reuse.parent
    if spec.kind != "compact" or retrain or p is None or p.model_checksum != model_checksum:
        return fresh
    try:
        old = IndexSpec(**p.index)
    except TypeError:
        return fresh
    trained_n = int(getattr(p, "index_trained_keyframes", 0) or p.keyframe_count)
    same_shape = (old.request() == spec.request() and old.input_dim == spec.input_dim
                  and bool(old.nlist) == bool(spec.nlist) and bool(old.pq_m) == bool(spec.pq_m))
    in_range = trained_n / RETRAIN_GROWTH_FACTOR <= n_rows <= trained_n * RETRAIN_GROWTH_FACTOR
    if not (same_shape and in_range and n_rows >= max(old.nlist, 1)):
        return fresh
    import faiss

    index = load_index(reuse.parent_dir / check_member_name(p.files.get("index", INDEX_NAME), str(reuse.parent_dir)), old)
    index.reset()  # keeps the trained transform and centroids, drops the vectors (a 3.0 one holds none)
    by = getattr(p, "index_trained_by", "") or p.version
    return TrainedIndex(old, index, by, trained_n) if isinstance(index, faiss.IndexPreTransform) else fresh


def drive_added(parent: MapManifest | None, reused: set[str], drives: list[str], version: str, created_utc: str) -> dict[str, dict]:
    """drive -> {version, utc} of the version its current rows were first encoded in."""
    old = (getattr(parent, "drive_added", None) or {}) if parent is not None else {}
    out = {}
    for d in drives:
        if d in reused and d in old:
            out[d] = old[d]
        elif d in reused and parent is not None:
            out[d] = {"version": parent.version, "utc": parent.created_utc}
        else:
            out[d] = {"version": version, "utc": created_utc}
    return out
