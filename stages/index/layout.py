"""Reading a map version's files in either layout: one rows file per drive (map 3.0) or one for all (< 3.0).

A 3.0 version's rows live in ``rows-<drive>.parquet`` files laid out drive by drive in the manifest's
``drives`` order; the flat index is not stored but built from those rows when the map is opened, and a
compact index is its stored trained part (``index.faiss``, no vectors) filled from the drives' code files.
So nothing whose size grows with the map has to be written when a drive is added (see
:mod:`stages.index.version_writer`). Every file is still named in the manifest with its sha256.
"""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import InputError
from schemas.map import (
    CODES_CONTRACT, DESCRIPTORS_CONTRACT, DESCRIPTORS_NAME, IndexSpec, MapManifest, check_member_name,
)
from schemas.versioning import read_metadata_version
from stages.io.atomic import sha256_file


def per_drive(manifest: MapManifest) -> bool:
    """True for a 3.0 version (one rows file per drive)."""
    return bool(manifest.drive_files)


def _parquet(path: Path, contract, what: str) -> pq.ParquetFile:
    try:
        pf = pq.ParquetFile(path)
    except FileNotFoundError:
        raise InputError(f"{path}: missing; the map version is incomplete or damaged, rebuild it") from None
    except (OSError, Exception) as exc:  # pyarrow raises ArrowInvalid / OSError
        raise InputError(f"{path}: not a readable {what} Parquet ({type(exc).__name__}); rebuild the map") from None
    read_metadata_version(pf.schema_arrow.metadata, contract, str(path))
    return pf


def read_table(path: Path, columns: list[str] | None = None) -> pa.Table:
    """One descriptors Parquet (checked contract); ``columns`` None reads every column. Columns a 1.x
    file predates (``view_yaw_deg``) are left out."""
    pf = _parquet(path, DESCRIPTORS_CONTRACT, "descriptors")
    if columns is not None:
        columns = [c for c in columns if c in pf.schema_arrow.names]
    return pf.read(columns=columns)


def drive_path(version_dir: Path, manifest: MapManifest, drive: str) -> Path:
    """The rows file of ``drive`` (3.0), checked to stay inside the version folder."""
    where = str(Path(version_dir) / "manifest.json")
    name = manifest.drive_files.get(drive)
    if name is None:
        raise InputError(f"{where}: no rows file for drive {drive}; the map is corrupt, rebuild it")
    return Path(version_dir) / check_member_name(name, where)


def read_rows(version_dir: Path, manifest: MapManifest, columns: list[str] | None = None) -> pa.Table:
    """Every row of the version in map (faiss id) order; ``keyframe_id`` is the map row in both layouts."""
    version_dir = Path(version_dir)
    if not per_drive(manifest):
        where = str(version_dir / "manifest.json")
        return read_table(version_dir / check_member_name(manifest.files.get("descriptors", DESCRIPTORS_NAME), where), columns)
    tables, first = [], 0
    for d in manifest.drives:
        t = read_table(drive_path(version_dir, manifest, d), columns)
        if "keyframe_id" in t.schema.names:
            i = t.schema.get_field_index("keyframe_id")
            t = t.set_column(i, t.schema.field(i), pa.array(np.arange(first, first + t.num_rows, dtype=np.int64)))
        tables.append(t)
        first += t.num_rows
    return pa.concat_tables(tables)


def descriptor_array(table: pa.Table) -> np.ndarray:
    """The ``descriptor`` column as an (N, D) float32 array."""
    col = table.column("descriptor").combine_chunks()
    dim = col.type.list_size
    return np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float32).reshape(-1, dim)


def iter_drive_descriptors(version_dir: Path, manifest: MapManifest) -> Iterator[tuple[str, np.ndarray]]:
    """(drive, (n, D) descriptors) of a 3.0 version, drive by drive in row order."""
    for d in manifest.drives:
        yield d, descriptor_array(read_table(drive_path(version_dir, manifest, d), ["descriptor"]))


def read_codes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(ivf_list (n,) int64, vector (n, dim) float32) of one drive's code file."""
    t = _parquet(path, CODES_CONTRACT, "compact-index codes").read()
    col = t.column("vector").combine_chunks()
    vec = np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float32).reshape(-1, col.type.list_size)
    return np.ascontiguousarray(t.column("ivf_list").to_numpy(), dtype=np.int64), np.ascontiguousarray(vec)


def verify_files(version_dir: Path, manifest: MapManifest) -> int:
    """Compare every file the manifest names with its sha256; return how many were checked.

    Raises:
        InputError: a file missing or not matching (a corrupt, swapped or tampered file).
    """
    version_dir = Path(version_dir)
    names = [*manifest.drive_files.values(), *manifest.code_files.values(), *manifest.files.values()]
    if per_drive(manifest):
        unhashed = sorted(n for n in names if n not in manifest.sha256)
        if unhashed:
            raise InputError(f"{version_dir / 'manifest.json'}: no sha256 for {', '.join(unhashed)}; the map is corrupt, rebuild it")
    checked = 0
    for name, want in sorted(manifest.sha256.items()):
        p = version_dir / check_member_name(name, str(version_dir / "manifest.json"))
        if not p.is_file():
            raise InputError(f"{p}: missing (the map manifest lists it); the map is corrupt, rebuild it")
        if sha256_file(p) != want:
            raise InputError(f"{p}: content does not match the map manifest (sha256); the map is corrupt, rebuild it")
        checked += 1
    return checked


def open_index(version_dir: Path, manifest: MapManifest, spec: IndexSpec):
    """The version's faiss index: read whole (< 3.0), built from the drive files (3.0 flat) or the stored
    trained index filled from the drives' code files (3.0 compact)."""
    from stages.index.faiss_index import build_index, load_index

    version_dir = Path(version_dir)
    where = str(version_dir / "manifest.json")
    if not per_drive(manifest):
        return load_index(version_dir / check_member_name(manifest.files.get("index", ""), where), spec)
    if spec.kind == "flat":
        index = build_index(spec)
        for _d, desc in iter_drive_descriptors(version_dir, manifest):
            index.add(desc)  # stored L2-normalised: no re-normalisation, the exact stored bytes are indexed
        return index
    index = load_index(version_dir / check_member_name(manifest.files.get("index", ""), where), spec)
    for d in manifest.drives:
        name = manifest.code_files.get(d)
        if name is None:
            raise InputError(f"{where}: no compact-index code file for drive {d}; the map is corrupt, rebuild it")
        add_codes(index, *read_codes(version_dir / check_member_name(name, where)))
    return index


def add_codes(index, ivf_list: np.ndarray, vectors: np.ndarray) -> None:
    """Append one drive's reduced rows to a compact index (ids continue from ``index.ntotal``)."""
    import faiss

    inner = faiss.downcast_index(index.index)
    n = len(vectors)
    if n == 0:
        return
    if vectors.shape[1] != inner.d:
        raise InputError(f"compact-index codes of dimension {vectors.shape[1]}, the index has {inner.d}; the map is corrupt, rebuild it")
    if isinstance(inner, faiss.IndexIVF):
        if ivf_list.min() < 0 or ivf_list.max() >= inner.nlist:
            raise InputError(f"compact-index codes name IVF lists outside 0..{inner.nlist - 1}; the map is corrupt, rebuild it")
        ids = np.arange(inner.ntotal, inner.ntotal + n, dtype=np.int64)
        inner.add_core(n, faiss.swig_ptr(vectors), faiss.swig_ptr(ids), faiss.swig_ptr(ivf_list))
    else:
        inner.add(vectors)
    index.ntotal = inner.ntotal
