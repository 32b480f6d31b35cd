"""Re-ingest without data loss: the new shard set is built beside the old one and swapped in when complete.

Layout: ``<shards>/.staging/<drive>/`` holds the set being written (resumable after an interruption) and
``<shards>/.staging/<drive>.lock`` an exclusive lock (one writer per drive). When the new set is complete
(its manifest written), it is exchanged with ``<shards>/<drive>`` in one atomic ``renameat2`` call
(RENAME_EXCHANGE, Linux); the old set, now in the staging folder, is then deleted. Where the exchange is
not available, the old set is first renamed to ``<drive>.old`` in the staging folder and restored by the
next run if the process died before the new one was in place. Until the swap, readers see the old set
byte for byte; a killed or failed ingest never touches it.
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import os
import shutil
from pathlib import Path
from typing import Iterator

from schemas.errors import WorkspaceError
from stages.io.atomic import fsync_dir

STAGING = ".staging"
_RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def staging_dir(final: Path) -> Path:
    """Where the new shard set of ``final`` (``<shards>/<drive>``) is written before the swap."""
    final = Path(final)
    return final.parent / STAGING / final.name


def _old_dir(final: Path) -> Path:
    return staging_dir(final).with_name(Path(final).name + ".old")


@contextlib.contextmanager
def drive_lock(final: Path) -> Iterator[None]:
    """Hold the exclusive ingest lock of one drive (released by the OS if the process dies).

    The lock file is removed on release; an acquirer that locked a file removed meanwhile retries on
    the new one, so two writers never both hold the lock.
    """
    lock_path = staging_dir(final).with_name(Path(final).name + ".lock")
    while True:
        lock_path.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except FileNotFoundError:  # the staging folder was just removed by a finishing writer
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise WorkspaceError(f"drive {Path(final).name}: another ingest is writing it now ({lock_path}); "
                                 f"wait for it to finish, then run again") from None
        try:
            same = os.stat(lock_path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            lock_path.unlink()
        os.close(fd)
        with contextlib.suppress(OSError):
            lock_path.parent.rmdir()  # only when empty: no other drive is being written


def recover_interrupted_swap(final: Path) -> None:
    """Put back an old set that a killed two-step swap left aside (only where the exchange is missing)."""
    old = _old_dir(final)
    if old.is_dir():
        if not Path(final).exists():
            os.rename(old, final)
            fsync_dir(Path(final).parent)
        else:
            shutil.rmtree(old, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically exchange two paths (renameat2 RENAME_EXCHANGE); False where the system lacks it."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def swap_in(staged: Path, final: Path) -> None:
    """Make the complete set ``staged`` the drive's set at ``final``; delete the set it replaces."""
    staged, final = Path(staged), Path(final)
    if not final.exists():
        os.rename(staged, final)
    elif _exchange(staged, final):
        shutil.rmtree(staged)  # now the old set
    else:
        old = _old_dir(final)
        os.rename(final, old)
        os.rename(staged, final)
        shutil.rmtree(old)
    fsync_dir(final.parent)
    fsync_dir(staged.parent)
