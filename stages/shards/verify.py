"""Shard-set verification: the parts on disk against what the drive's manifest lists.

Every reader of a shard set (build-map, train, ingest's up-to-date check) goes through
:func:`verify_shard_set` and then reads exactly the parts it returns. Checked per listed part: a plain
part name (no paths), the file exists, its row count (Parquet footer) and byte size match the manifest,
and, unless the caller opts out, its SHA-256. A part file on disk that the manifest does not list is not
read; the result carries a warning naming it.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from schemas.errors import InputError
from schemas.shard import SHARD_SET_CONTRACT
from schemas.versioning import check_seal
from stages.io.atomic import sha256_file

MANIFEST = "manifest.json"
_PART_RE = re.compile(r"^part-\d{5}\.parquet$")


@dataclass
class VerifiedShardSet:
    """A drive's shard set whose listed parts matched its manifest."""

    drive: str
    folder: Path
    manifest: dict[str, Any]
    manifest_sha256: str  # of the manifest's bytes: the drive's fingerprint for maps and models
    parts: list[Path]  # the manifest's parts, in its order
    warnings: list[str] = field(default_factory=list)


def _fail(drive: str, folder: Path, what: str) -> InputError:
    return InputError(f"drive {drive}: {what} ({folder}); re-ingest the drive: "
                      f"`modalink ingest LOG --drive-id {drive}`")


def read_shard_manifest(folder: Path, drive: str) -> tuple[dict[str, Any], str]:
    """The manifest of ``folder`` and the SHA-256 of its bytes (InputError when missing or unreadable)."""
    path = Path(folder) / MANIFEST
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: missing; the drive's ingest did not finish, run `modalink ingest` again") from None
    try:
        data = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON ({exc}); re-run `modalink ingest` for drive {drive}") from None
    if not isinstance(data, dict):
        raise _fail(drive, Path(folder), f"{MANIFEST} is not a JSON object")
    return data, hashlib.sha256(raw).hexdigest()


def check_set_manifest(manifest: dict[str, Any], where: Path, drive: str) -> None:
    """The manifest is a shard-set manifest of a version this reader knows, and (1.1 on) its content is what
    ingest wrote: an edited GNSS track or part list would otherwise be mapped silently."""
    remedy = f"re-ingest the drive: `modalink ingest LOG --drive-id {drive}`"
    if manifest.get("schema", SHARD_SET_CONTRACT.name) != SHARD_SET_CONTRACT.name:
        raise InputError(f"{where}: not a modalink shard-set manifest (schema {manifest.get('schema')!r}); {remedy}")
    if SHARD_SET_CONTRACT.check(manifest.get("schema_version", "1.0"), str(where)) >= (1, 1):
        check_seal(manifest, str(where), remedy)


def part_rows(path: Path) -> int:
    """Row count of a Parquet part from its footer (InputError naming the file when unreadable)."""
    try:
        return pq.read_metadata(path).num_rows
    except (pa.ArrowException, OSError, ValueError) as exc:  # UnicodeDecodeError: a damaged footer string
        raise InputError(f"{path}: not a readable Parquet shard ({type(exc).__name__}: {exc}); re-run ingest for "
                         "this drive") from None


def verify_shard_set(folder: Path, drive: str | None = None, check_sha256: bool = True) -> VerifiedShardSet:
    """Check the parts of one drive's shard folder against its manifest; return what to read.

    Args:
        folder: ``<workspace>/shards/<drive>``.
        drive: the drive id the caller expects (default: the folder name); the manifest must say the same.
        check_sha256: hash every part (default). False checks names, row counts and sizes only: for huge
            sets, where reading every byte before use costs too much.

    Raises:
        InputError: one line naming the drive, the part and what differs, and saying to re-ingest.
    """
    folder = Path(folder)
    drive = drive or folder.name
    manifest, manifest_sha = read_shard_manifest(folder, drive)
    check_set_manifest(manifest, folder / MANIFEST, drive)
    if manifest.get("drive_id", drive) != drive:
        raise _fail(drive, folder, f"the manifest is drive {manifest.get('drive_id')!r}'s")
    listed = manifest.get("parts")
    if not isinstance(listed, list) or not listed:
        raise _fail(drive, folder, "the manifest lists no shard parts")
    parts: list[Path] = []
    for entry in listed:
        name = entry.get("name") if isinstance(entry, dict) else None
        if not isinstance(name, str) or not _PART_RE.match(name):
            raise _fail(drive, folder, f"the manifest lists {name!r}, not a part name (part-NNNNN.parquet)")
        path = folder / name
        if not path.is_file():
            raise _fail(drive, folder, f"{name} is listed in the manifest but missing")
        if "rows" in entry and (rows := part_rows(path)) != entry["rows"]:
            said = entry["rows"]
            said = said if isinstance(said, int) and not isinstance(said, bool) else f"{said!r} (not a row count)"
            raise _fail(drive, folder, f"{name} has {rows} rows, the manifest says {said}")
        size = path.stat().st_size
        if size != entry.get("size"):
            raise _fail(drive, folder, f"{name} is {size} bytes, the manifest says {entry.get('size')}")
        if check_sha256 and sha256_file(path) != entry.get("sha256"):
            raise _fail(drive, folder, f"{name} has sha256 {sha256_file(path)[:16]}..., the manifest says "
                                       f"{str(entry.get('sha256'))[:16]}...")
        parts.append(path)
    names = {p.name for p in parts}
    extra = sorted(p.name for p in folder.glob("part-*.parquet") if p.name not in names)
    warnings = [f"drive {drive}: {', '.join(extra)} in {folder} not listed in the manifest; not read"] if extra else []
    return VerifiedShardSet(drive, folder, manifest, manifest_sha, parts, warnings)


def describe_parts(parts: list[Path]) -> list[dict[str, Any]]:
    """The manifest's ``parts`` entries of written part files: name, rows, size, sha256."""
    return [{"name": p.name, "rows": part_rows(p), "size": p.stat().st_size, "sha256": sha256_file(p)} for p in parts]
