"""Where executor tasks read and write: local paths, or any pyarrow filesystem URI.

A plain path works on one machine and on a cluster whose nodes mount the same shared filesystem at the
same path (NFS, Lustre, CephFS, a FUSE-mounted bucket). A URI (``file:///data/ws``, ``s3://bucket/ws``,
``gs://bucket/ws``, ``hdfs://nn/ws``) is opened with ``pyarrow.fs.FileSystem.from_uri``: inputs are
copied to a local temp folder on the worker, outputs are written locally (atomically, as everywhere)
and then uploaded with the drive's ``manifest.json`` last, so a reader of the shared store never sees a
half shard set. Which URI schemes work is pyarrow's build: file always; s3, gs and hdfs when pyarrow was
built with them (the pip wheels have s3 and gs).
"""
from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from schemas.errors import InputError

MANIFEST = "manifest.json"


def is_uri(location: str | Path) -> bool:
    """True for ``scheme://...`` locations (pyarrow filesystems), False for plain paths."""
    return "://" in str(location)


def filesystem(uri: str):
    """(pyarrow FileSystem, path inside it) for a URI; an InputError names the URI when it cannot open."""
    import pyarrow.fs as pafs

    try:
        return pafs.FileSystem.from_uri(uri)
    except (ValueError, OSError, TypeError) as exc:
        raise InputError(f"cannot open storage {uri!r} ({exc}); use a local path or a pyarrow URI "
                         f"such as file:///abs/path or s3://bucket/prefix") from None


def join(location: str, *parts: str) -> str:
    """Join path parts onto a path or a URI."""
    if is_uri(location):
        return "/".join([str(location).rstrip("/"), *parts])
    return str(Path(location, *parts))


def basename(location: str | Path) -> str:
    """Last component of a path or a URI."""
    return str(location).rstrip("/").rsplit("/", 1)[-1]


def exists(location: str) -> bool:
    """Whether a path or URI names an existing file or folder."""
    if not is_uri(location):
        return Path(location).exists()
    import pyarrow.fs as pafs

    fs, path = filesystem(location)
    return fs.get_file_info(path).type != pafs.FileType.NotFound


@contextlib.contextmanager
def local_copy(location: str) -> Iterator[Path]:
    """A local path holding ``location``: the path itself, or a temp copy of a URI (file or folder)."""
    if not is_uri(location):
        yield Path(location)
        return
    import pyarrow.fs as pafs

    fs, path = filesystem(location)
    info = fs.get_file_info(path)
    if info.type == pafs.FileType.NotFound:
        raise InputError(f"{location}: not found; check the URI")
    tmp = Path(tempfile.mkdtemp(prefix="modalink-in-"))
    try:
        # Keep the base name: drive ids and the shard provenance come from it.
        dest = tmp / basename(path)
        if info.type == pafs.FileType.Directory:
            dest.mkdir()
        pafs.copy_files(path, str(dest), source_filesystem=fs, destination_filesystem=pafs.LocalFileSystem())
        yield dest
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def fetch_file(location: str, dest: Path) -> bool:
    """Copy one file from a URI to ``dest`` if it exists; returns whether it did."""
    import pyarrow.fs as pafs

    fs, path = filesystem(location)
    if fs.get_file_info(path).type != pafs.FileType.File:
        return False
    with fs.open_input_stream(path) as src, open(dest, "wb") as out:
        shutil.copyfileobj(src, out)
    return True


def publish_shard_dir(local_dir: Path, dest_uri: str) -> None:
    """Upload a finished local shard folder to ``dest_uri``: parts first, ``manifest.json`` last.

    The remote manifest is removed first (the remote set is then "not complete", which readers skip),
    parts that the new set does not have are deleted, and the new manifest is written last.
    """
    import pyarrow.fs as pafs

    fs, root = filesystem(dest_uri)
    manifest_remote = f"{root}/{MANIFEST}"
    with contextlib.suppress(FileNotFoundError, OSError):
        fs.delete_file(manifest_remote)
    fs.create_dir(root, recursive=True)
    keep = {p.name for p in local_dir.glob("part-*.parquet")}
    for info in fs.get_file_info(pafs.FileSelector(root, allow_not_found=True)):
        if info.base_name.startswith("part-") and info.base_name not in keep:
            fs.delete_file(info.path)
    local = pafs.LocalFileSystem()
    for name in sorted(keep) + [MANIFEST]:
        pafs.copy_files(str(local_dir / name), f"{root}/{name}", source_filesystem=local, destination_filesystem=fs)
