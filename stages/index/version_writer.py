"""Writing the files of a 3.0 map version: one rows file per drive, and a compact index's parts.

Cost of a version is what changes, not what the map holds: a drive whose rows are reusable (same reuse
key, :mod:`stages.index.incremental`) gets the parent's file as a hard link -- the same bytes, nothing
read or written -- and the parent's sha256 for it, and so does its compact-index code file while the
parent's trained index is kept. Only new or changed drives are encoded and written. A flat index is not
stored (it is the rows' descriptors, indexed when the map is opened, see :mod:`stages.index.layout`).

Rows of a parent in the pre-3.0 layout (one ``descriptors.parquet``) are copied into per-drive files
once, every column's values as stored, so the next version can link them.
"""
from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import InputError
from schemas.map import INDEX_NAME, codes_file_name, codes_schema, descriptors_schema, drive_file_name
from stages.index.faiss_index import (
    assemble_compact, normalise, reduce_descriptors, save_index, train_inner, train_pca,
)
from stages.index.geometry import pose_columns
from stages.index.layout import descriptor_array, per_drive, read_table
from stages.io.atomic import sha256_file


def link_or_copy(src: Path, dst: Path) -> None:
    """``dst`` becomes ``src``'s bytes: a hard link, or a copy where the file system refuses links."""
    try:
        os.link(src, dst)
    except FileNotFoundError:
        raise InputError(f"{src}: missing; the parent map version is damaged, rebuild the map (--rebuild)") from None
    except OSError:  # EXDEV, EMLINK, EPERM (no hard links here): same bytes by copying
        shutil.copyfile(src, dst)


class Reservoir:
    """A uniform random sample of ``size`` rows out of a stream (Algorithm R, fixed seed: reproducible)."""

    def __init__(self, size: int, dim: int, seed: int = 0):
        self.rows = np.empty((size, dim), np.float32)
        self.seen = 0
        self.rng = np.random.default_rng(seed)

    def add(self, x: np.ndarray) -> None:
        """Offer every row of ``x`` (N, dim) to the sample."""
        for v in x:
            if self.seen < len(self.rows):
                self.rows[self.seen] = v
            else:
                j = int(self.rng.integers(0, self.seen + 1))
                if j < len(self.rows):
                    self.rows[j] = v
            self.seen += 1

    def sample(self) -> np.ndarray:
        """The rows sampled so far."""
        return self.rows[: min(self.seen, len(self.rows))]


@dataclass
class VersionFiles:
    """The files a version's temp folder holds so far, as the manifest names them."""

    tmp: Path
    dim: int
    drive_files: dict[str, str] = field(default_factory=dict)
    drive_rows: dict[str, int] = field(default_factory=dict)
    code_files: dict[str, str] = field(default_factory=dict)
    files: dict[str, str] = field(default_factory=dict)  # 'index' for a compact map
    sha256: dict[str, str] = field(default_factory=dict)
    frames: set[str] = field(default_factory=set)
    linked: set[str] = field(default_factory=set)  # drives whose rows file is the parent's

    def manifest_fields(self) -> dict[str, Any]:
        """The manifest entries these files make."""
        return {"drive_files": dict(sorted(self.drive_files.items())), "drive_rows": dict(sorted(self.drive_rows.items())),
                "code_files": dict(sorted(self.code_files.items())), "files": dict(self.files),
                "sha256": dict(sorted(self.sha256.items()))}

    def link(self, table: dict[str, str], drive: str, parent_dir: Path, parent, name: str) -> None:
        """Take the parent's file ``parent_table[drive]`` as ``name`` with the parent's sha256."""
        src = table[drive]
        want = parent.sha256.get(src)
        if not want:
            raise InputError(f"{parent_dir}/manifest.json: no sha256 for {src}; rebuild the map (--rebuild)")
        link_or_copy(parent_dir / src, self.tmp / name)
        self.sha256[name] = want

    def drive_writer(self, drive: str) -> "DriveWriter":
        """A writer of ``drive``'s rows file (use as a context manager)."""
        return DriveWriter(self, drive)


class DriveWriter:
    """Rows of one drive into ``rows-<drive>.parquet`` (``keyframe_id`` = row in the file)."""

    def __init__(self, files: VersionFiles, drive: str):
        self.files, self.drive, self.rows = files, drive, 0
        self.name = drive_file_name(drive)
        self.schema = descriptors_schema(files.dim)
        self.writer = pq.ParquetWriter(files.tmp / self.name, self.schema, compression="zstd")

    def __enter__(self) -> "DriveWriter":
        return self

    def __exit__(self, exc_type, *_):
        self.writer.close()
        if exc_type is None:
            self.files.drive_files[self.drive] = self.name
            self.files.drive_rows[self.drive] = self.rows
            self.files.sha256[self.name] = sha256_file(self.files.tmp / self.name)

    def add_encoded(self, meta: dict[str, list], d: np.ndarray) -> None:
        """One batch of encoded views (``meta`` columns of :func:`stages.index.view_render.iter_view_batches`)."""
        b, dim = len(d), self.files.dim
        T = np.asarray(meta["T_world_cam"], dtype=np.float64).reshape(-1, 4, 4)
        cols = {"keyframe_id": np.arange(self.rows, self.rows + b, dtype=np.int64), "drive": meta["drive"],
                "keyframe_index": np.asarray(meta["keyframe_index"], np.int32),
                "view_yaw_deg": np.asarray(meta["view_yaw_deg"], np.float32),
                "stamp_ns": np.asarray(meta["stamp_ns"], np.int64), **pose_columns(T),
                "T_world_cam": pa.FixedSizeListArray.from_arrays(pa.array(T.reshape(-1)), 16),
                "descriptor": pa.FixedSizeListArray.from_arrays(pa.array(d.reshape(-1)), dim)}
        self.writer.write_table(pa.table(cols, schema=self.schema))
        self.files.frames.update(meta["world_frame"])
        self.rows += b

    def add_table(self, table: pa.Table) -> None:
        """Rows copied from a pre-3.0 parent: every column as stored, ``keyframe_id`` renumbered."""
        n = table.num_rows
        ids = pa.array(np.arange(self.rows, self.rows + n, dtype=np.int64))
        table = table.set_column(table.schema.get_field_index("keyframe_id"), self.schema.field("keyframe_id"), ids)
        self.writer.write_table(table.cast(self.schema) if table.schema != self.schema else table)
        self.rows += n


def write_rows(tmp: Path, sets: list[Any], reuse, encode: Callable[[list[Any]], Iterator[tuple[Any, Any]]], dim: int,
               expect_rows: dict[str, int], sink: Reservoir | None = None,
               on_progress: Callable[[int], None] | None = None) -> VersionFiles:
    """Every drive's rows file, in drive-name order: linked from the parent, copied from a pre-3.0 one, or encoded.

    Args:
        encode: ``encode([shard_set])`` -> (metadata columns, descriptors) batches of that drive only.
        expect_rows: drive -> rows it must have (keyframes x views); anything else means the inputs changed.
        sink: fed every descriptor in row order (a compact index's PCA sample), or None.
    """
    files = VersionFiles(Path(tmp), dim)
    parent_dir, parent = reuse.parent_dir, reuse.parent
    for s in sorted(sets, key=lambda s: s.drive):
        if s.drive in reuse.drives and per_drive(parent):
            files.link(parent.drive_files, s.drive, parent_dir, parent, drive_file_name(s.drive))
            files.drive_files[s.drive] = drive_file_name(s.drive)
            files.drive_rows[s.drive] = int(parent.drive_rows.get(s.drive, -1))
            files.linked.add(s.drive)
            files.frames.add(parent.world_frame)
            if sink is not None:
                sink.add(descriptor_array(read_table(tmp / drive_file_name(s.drive), ["descriptor"])))
        else:
            with files.drive_writer(s.drive) as w:
                if s.drive in reuse.drives:  # a pre-3.0 parent: its rows of this drive, copied
                    for table in reuse._read_drive(s.drive):
                        w.add_table(table)
                        if sink is not None:
                            sink.add(descriptor_array(table))
                    files.frames.add(parent.world_frame)
                else:
                    for meta, d in encode([s]):
                        d = normalise(np.asarray(d, dtype=np.float32))
                        if d.shape != (len(meta["stamp_ns"]), dim):
                            raise InputError(f"encoder returned descriptors of shape {d.shape}, expected ({len(meta['stamp_ns'])}, {dim}); the model file is inconsistent")
                        if w.rows + len(d) > expect_rows[s.drive]:
                            raise InputError("the shards changed while the map was being built; run `modalink build-map` again")
                        w.add_encoded(meta, d)
                        if sink is not None:
                            sink.add(d)
                        if on_progress is not None:
                            on_progress(len(d))
        if files.drive_rows[s.drive] != expect_rows[s.drive]:
            raise InputError("the shards changed while the map was being built; run `modalink build-map` again")
        if on_progress is not None and (s.drive in reuse.drives):
            on_progress(expect_rows[s.drive])
    return files


def write_codes(files: VersionFiles, drive: str, ivf_list: np.ndarray, reduced: np.ndarray) -> None:
    """One drive's compact-index code file."""
    name = codes_file_name(drive)
    schema = codes_schema(reduced.shape[1])
    table = pa.table({"ivf_list": np.asarray(ivf_list, np.int64),
                      "vector": pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(reduced).reshape(-1)), reduced.shape[1])},
                     schema=schema)
    pq.write_table(table, files.tmp / name, compression="none")  # reduced floats do not compress
    files.code_files[drive] = name
    files.sha256[name] = sha256_file(files.tmp / name)


def drive_codes(template, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(IVF list, reduced row) of each descriptor under the trained compact index ``template``."""
    import faiss

    pca = faiss.downcast_VectorTransform(template.chain.at(0))
    reduced = reduce_descriptors(pca, descriptors)
    inner = faiss.downcast_index(template.index)
    if isinstance(inner, faiss.IndexIVF) and len(reduced):
        return inner.quantizer.assign(reduced, 1).reshape(-1).astype(np.int64), reduced
    return np.full(len(reduced), -1, np.int64), reduced


def write_compact(files: VersionFiles, spec, trained, reuse, sample: np.ndarray | None, seed: int = 0):
    """``index.faiss`` (trained, no vectors) and every drive's code file; returns the spec of the index.

    ``trained.index`` (the parent's trained parts) is kept: linked with the reused drives' code files when
    the parent is a 3.0 version. Otherwise PCA and IVF are trained afresh from ``sample`` and all rows.
    """
    parent = reuse.parent
    if trained.index is not None:
        template, out_spec = trained.index, trained.spec
        keep = per_drive(parent) and parent.files.get("index")
        if keep:
            files.link(parent.files, "index", reuse.parent_dir, parent, INDEX_NAME)
        else:
            save_index(template, files.tmp / INDEX_NAME)
            files.sha256[INDEX_NAME] = sha256_file(files.tmp / INDEX_NAME)
        files.files["index"] = INDEX_NAME
        for d in sorted(files.drive_files):
            if keep and d in files.linked and d in parent.code_files:
                files.link(parent.code_files, d, reuse.parent_dir, parent, codes_file_name(d))
                files.code_files[d] = codes_file_name(d)
            else:
                write_codes(files, d, *drive_codes(template, _drive_descriptors(files, d)))
        return out_spec
    pca = train_pca(spec, sample, seed)
    reduced = {d: reduce_descriptors(pca, _drive_descriptors(files, d)) for d in sorted(files.drive_files)}
    inner = train_inner(spec, np.concatenate(list(reduced.values())), seed)
    template = assemble_compact(spec, pca, inner)
    save_index(template, files.tmp / INDEX_NAME)
    files.files["index"] = INDEX_NAME
    files.sha256[INDEX_NAME] = sha256_file(files.tmp / INDEX_NAME)
    for d, r in reduced.items():
        lists = inner.quantizer.assign(r, 1).reshape(-1).astype(np.int64) if spec.nlist and len(r) else np.full(len(r), -1, np.int64)
        write_codes(files, d, lists, r)
    return spec


def _drive_descriptors(files: VersionFiles, drive: str) -> np.ndarray:
    return descriptor_array(read_table(files.tmp / files.drive_files[drive], ["descriptor"]))
