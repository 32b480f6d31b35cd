"""Read and write poses.parquet (schemas/poses.py), atomically and with the contract in its metadata."""
from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import InputError
from schemas.poses import HEADING_COLS, IMAGE_COLS, MARGIN_COLS, POSES_CONTRACT, POSES_SCHEMA, PRIOR_COLS, REQUIRED_COLS
from schemas.versioning import read_metadata_version
from stages.io.atomic import atomic_path


def poses_table(columns: dict, metadata: dict[str, str]) -> pa.Table:
    """Build a poses table from column lists, with ``modalink.*`` file metadata added.

    The optional ``image_*`` (sequence filter only), heading, prior and margin columns are null when not given.
    """
    n = len(next(iter(columns.values()))) if columns else 0
    columns = {**{c: [None] * n for c in IMAGE_COLS + HEADING_COLS + PRIOR_COLS + MARGIN_COLS}, **columns}
    meta = {**POSES_SCHEMA.metadata, **{f"modalink.{k}".encode(): str(v).encode() for k, v in metadata.items()}}
    return pa.table(columns, schema=POSES_SCHEMA.with_metadata(meta))


def write_poses(table: pa.Table, path: Path) -> None:
    """Write poses.parquet atomically (temp file, fsync, rename), each page with its CRC: a flipped bit in the
    values (about 1 in 16 single-bit flips of a small file otherwise reads as other numbers) is then refused."""
    with atomic_path(Path(path)) as tmp:
        pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)


def read_poses(path: Path) -> pa.Table:
    """Read poses.parquet, refusing files that are not (or newer than) the poses contract."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: not found; write it with `modalink localize LOG --out {path.name}`")
    try:
        table = pq.read_table(path, page_checksum_verification=True)  # files written without CRCs read as before
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{path}: not a readable Parquet file ({str(exc)[:100]}); re-run `modalink localize`") from None
    read_metadata_version(table.schema.metadata, POSES_CONTRACT, str(path))
    missing = [c for c in REQUIRED_COLS if c not in table.column_names]
    if missing:
        raise InputError(f"{path}: poses file lacks columns {', '.join(missing)}; re-run `modalink localize`")
    for f in table.schema:
        if f.name in POSES_SCHEMA.names and not f.type.equals(POSES_SCHEMA.field(f.name).type) \
                and not pa.types.is_null(f.type):  # an all-null optional column may be written untyped
            raise InputError(f"{path}: column {f.name} is {f.type}, the poses contract has "
                             f"{POSES_SCHEMA.field(f.name).type}; the file was not written by `modalink localize`")
    return table


def poses_metadata(table: pa.Table) -> dict[str, str]:
    """The ``modalink.*`` file metadata of a poses table, keys without the prefix."""
    meta = table.schema.metadata or {}
    return {k.decode()[len("modalink."):]: v.decode() for k, v in meta.items() if k.startswith(b"modalink.")}
