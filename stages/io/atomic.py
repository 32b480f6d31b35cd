"""Atomic outputs: write into a temp name in the same folder, fsync, rename. Nothing partial is visible.

Temp names carry the writer's process id (``.tmp-<final name>.<pid>.<random>``), so a cleaner can tell a
dead writer's leftovers (removed) from a live writer's files (kept): :func:`remove_stale_temps` serves
shard folders and the map store alike.
"""
from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

TMP_PREFIX = ".tmp-"


def fsync_dir(path: Path) -> None:
    """fsync a directory so a rename inside it is durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _process_umask() -> int:
    mask = os.umask(0o022)  # the only way to read it is to set it: once, at import, before any thread writes
    os.umask(mask)
    return mask


_UMASK = _process_umask()


def as_created(path: Path, folder: bool = False) -> None:
    """Give a temp file or folder the mode a plain ``open`` / ``mkdir`` would (0666 / 0777 less the umask):
    mkstemp and mkdtemp make them private (0600 / 0700), which a rename would carry onto the published file."""
    os.chmod(path, (0o777 if folder else 0o666) & ~_UMASK)


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temp path beside ``final``; on success fsync it and rename it onto ``final``.

    On any exception the temp file is removed and ``final`` is untouched.
    """
    final = Path(final)
    make_folder(final.parent)
    fd, tmp_name = tempfile.mkstemp(prefix=temp_prefix(final.name), dir=final.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    as_created(tmp)
    with naming_os_errors(final):
        try:
            yield tmp
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, final)
            fsync_dir(final.parent)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            raise


@contextlib.contextmanager
def naming_os_errors(path: Path) -> Iterator[None]:
    """An OSError that names no file (pyarrow's and matplotlib's writers raise such) leaves the block as one
    naming ``path``, the file or folder being written; anything else passes as it is."""
    try:
        yield
    except OSError as exc:
        if exc.errno and exc.filename is None:
            raise OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(path)) from exc
        raise


def make_folder(folder: Path) -> None:
    """``mkdir -p``; a file in the way is the OS's "Not a directory" naming it (mkdir says "File exists")."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        blocker = next((p for p in (folder, *folder.parents) if p.exists() and not p.is_dir()), folder)
        raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(blocker)) from None


def write_bytes_atomic(final: Path, data: bytes) -> None:
    """Atomically replace ``final`` with ``data``."""
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(final: Path, obj: Any) -> None:
    """Atomically write ``obj`` as pretty, key-sorted JSON (stable bytes for identical content)."""
    write_bytes_atomic(final, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file, streamed."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def temp_prefix(name: str) -> str:
    """Prefix of a temp file or folder written by this process for the final name ``name``."""
    return f"{TMP_PREFIX}{name}.{os.getpid()}."


def temp_writer_pid(path: Path) -> int | None:
    """The process id in a temp name ``.tmp-<name>.<pid>.<random>`` (the random part has no dots), or None."""
    fields = Path(path).name[len(TMP_PREFIX):].split(".")
    return int(fields[-2]) if len(fields) >= 3 and fields[-2].isdigit() else None


def pid_alive(pid: int) -> bool:
    """Whether a process with this id runs on this machine (one we may not signal counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temps(folder: Path) -> int:
    """Delete temp files and folders of writers that no longer run (killed, crashed); return how many.

    A temp name with a live process id other than this one belongs to a writer at work and is kept.
    """
    import shutil

    folder = Path(folder)
    if not folder.is_dir():
        return 0
    n = 0
    for p in folder.glob(TMP_PREFIX + "*"):
        pid = temp_writer_pid(p)
        if pid is not None and pid != os.getpid() and pid_alive(pid):
            continue  # another process is writing it right now
        with contextlib.suppress(OSError):
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()
            n += 1
    return n
