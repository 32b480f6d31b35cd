"""Read and write poses.parquet (schemas/poses.py), atomically and with the contract in its metadata."""
from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import InputError
from schemas.poses import HEADING_COLS, IMAGE_COLS, MARGIN_COLS, POSES_CONTRACT, POSES_SCHEMA, PRIOR_COLS, REQUIRED_COLS
from schemas.versioning import SEAL_KEY, content_sha256, read_metadata_version
from stages.io.atomic import atomic_path


def poses_table(columns: dict, metadata: dict[str, str]) -> pa.Table:
    """Build a poses table from column lists, with ``modalink.*`` file metadata added.

    The optional ``image_*`` (sequence filter only), heading, prior and margin columns are null when not given.
    """
    n = len(next(iter(columns.values()))) if columns else 0
    columns = {**{c: [None] * n for c in IMAGE_COLS + HEADING_COLS + PRIOR_COLS + MARGIN_COLS}, **columns}
    meta = {**POSES_SCHEMA.metadata, **{f"modalink.{k}".encode(): str(v).encode() for k, v in metadata.items()}}
    return pa.table(columns, schema=POSES_SCHEMA.with_metadata(meta))


_SEAL_META = f"modalink.{SEAL_KEY}".encode()


def _footer_doc(schema: pa.Schema) -> dict:
    """What the footer seal covers: the ``modalink.*`` metadata but the seal, and each column's name and type."""
    meta = {k.decode(errors="replace"): v.decode(errors="replace") for k, v in (schema.metadata or {}).items()
            if k.startswith(b"modalink.") and k != _SEAL_META}
    return {"metadata": meta, "columns": [[f.name, _type_name(f.type)] for f in schema]}


def _type_name(t: pa.DataType) -> str:
    """A column type as text, without a list's item name (Parquet renames it from 'item' to 'element')."""
    return f"list<{_type_name(t.value_type)}>" if pa.types.is_list(t) else str(t)


def write_poses(table: pa.Table, path: Path) -> None:
    """Write poses.parquet atomically (temp file, fsync, rename), each page with its CRC: a flipped bit in the
    values (about 1 in 16 single-bit flips of a small file otherwise reads as other numbers) is then refused;
    the footer (metadata and column names, which Parquet does not checksum) is sealed by its SHA-256."""
    seal_value = content_sha256(_footer_doc(table.schema)).encode()
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), _SEAL_META: seal_value})
    with atomic_path(Path(path)) as tmp:
        pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)


def read_poses(path: Path) -> pa.Table:
    """Read poses.parquet, refusing files that are not (or newer than) the poses contract."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: not found; write it with `modalink localize LOG --out {path.name}`")
    try:
        table = pq.read_table(path, page_checksum_verification=True)  # files written without CRCs read as before
    except (pa.ArrowException, OSError, ValueError) as exc:  # UnicodeDecodeError: a damaged footer string
        raise InputError(f"{path}: not a readable Parquet file ({str(exc)[:100]}); re-run `modalink localize`") from None
    major, minor = read_metadata_version(table.schema.metadata, POSES_CONTRACT, str(path))
    try:
        table.schema.names  # noqa: B018 - pyarrow decodes the names only now
    except UnicodeDecodeError:
        raise InputError(f"{path}: a column name is not UTF-8 text (the footer is damaged); re-run "
                         "`modalink localize`") from None
    if (major, minor) >= (1, 5):
        found = (table.schema.metadata or {}).get(_SEAL_META, b"").decode(errors="replace")
        if found != content_sha256(_footer_doc(table.schema)):
            raise InputError(f"{path}: its metadata or column names do not match its modalink.{SEAL_KEY} (the footer "
                             "is damaged or was edited); re-run `modalink localize`")
    # the columns a poses file of its version has (localize writes them all, null where unused)
    wanted = REQUIRED_COLS + tuple(c for since, cols in _COLUMNS_SINCE if (major, minor) >= since for c in cols)
    missing = [c for c in wanted if c not in table.column_names]
    if missing:
        raise InputError(f"{path}: poses file (contract {major}.{minor}) lacks columns {', '.join(missing)}; the file is "
                         "damaged or was not written by `modalink localize`: re-run it")
    _check_metadata(table, path)
    for f in table.schema:
        if f.name in POSES_SCHEMA.names and not f.type.equals(POSES_SCHEMA.field(f.name).type) \
                and not pa.types.is_null(f.type):  # an all-null optional column may be written untyped
            raise InputError(f"{path}: column {f.name} is {f.type}, the poses contract has "
                             f"{POSES_SCHEMA.field(f.name).type}; the file was not written by `modalink localize`")
    return table


_COLUMNS_SINCE = (((1, 1), IMAGE_COLS), ((1, 2), HEADING_COLS), ((1, 3), PRIOR_COLS), ((1, 4), MARGIN_COLS))
# file metadata read as whole numbers, with their least value
_COUNT_METADATA = {"map_keyframes": 1, "map_rows": 1, "top_k": 1, "sequence_window": 0}


def _check_metadata(table: pa.Table, path: Path) -> None:
    """The ``modalink.*`` metadata is UTF-8 text and its counts are whole numbers in range (InputError)."""
    try:
        meta = poses_metadata(table)
    except UnicodeDecodeError:
        raise InputError(f"{path}: the file's modalink metadata is not UTF-8 text (damaged); re-run "
                         "`modalink localize`") from None
    for key, least in _COUNT_METADATA.items():
        if key not in meta:
            continue
        try:
            ok = int(meta[key]) >= least
        except ValueError:
            ok = False
        if not ok:
            raise InputError(f"{path}: metadata modalink.{key} = {meta[key][:40]!r} is not a whole number >= {least}; the "
                             "file is damaged or was not written by `modalink localize`: re-run it")


def poses_metadata(table: pa.Table) -> dict[str, str]:
    """The ``modalink.*`` file metadata of a poses table, keys without the prefix."""
    meta = table.schema.metadata or {}
    return {k.decode()[len("modalink."):]: v.decode() for k, v in meta.items() if k.startswith(b"modalink.")}
