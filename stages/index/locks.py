"""Locks of a map folder that a killed process cannot leave held: ``flock`` on open files.

The kernel drops an ``flock`` when the last descriptor of the open file closes, which includes the death
of the holding process (``kill -9``, OOM), so no lock here ever needs a manual cleanup.

publish lock   ``<map>/.publish.lock``, exclusive: the compare-and-swap of ``CURRENT`` (check that it
               still names the version a build started from, rename the new version, switch) and the
               removal of versions run under it, so two publishers never both derive from one CURRENT.
reader lease   a shared lock on ``<map>/vNNNN/manifest.json`` held by every opened map
               (:class:`ReaderLease`) for as long as it lives; ``prune`` takes the exclusive lock without
               waiting and leaves any version it cannot get alone.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

from schemas.errors import InputError

PUBLISH_LOCK_NAME = ".publish.lock"


@contextlib.contextmanager
def publish_lock(map_dir: Path) -> Iterator[None]:
    """Hold the map's exclusive publish lock (blocking; released on exit or on the holder's death)."""
    map_dir = Path(map_dir)
    map_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(map_dir / PUBLISH_LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing drops the lock


class ReaderLease:
    """A shared lock on one version's manifest: ``prune`` never removes a version somebody reads."""

    def __init__(self, version_dir: Path):
        self.version_dir = Path(version_dir)
        self._fd: int | None = None
        path = self.version_dir / "manifest.json"
        try:
            self._fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            raise InputError(f"{path}: missing; the map version was removed or never finished, see `modalink maps show`") from None
        try:
            fcntl.flock(self._fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            self.close()
            raise InputError(f"{self.version_dir}: the map version is being pruned; use another version (see `modalink maps show`)") from None
        if not path.exists() or os.stat(path).st_ino != os.fstat(self._fd).st_ino:
            self.close()  # pruned between our open and our lock
            raise InputError(f"{self.version_dir}: the map version was pruned; use another version (see `modalink maps show`)")

    def close(self) -> None:
        """Release the lease (also done by the kernel when the process ends)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __del__(self):
        self.close()


def try_exclusive(version_dir: Path) -> int | None:
    """An fd holding the exclusive lock on ``version_dir``'s manifest, or None while a reader holds a lease."""
    try:
        fd = os.open(Path(version_dir) / "manifest.json", os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd
