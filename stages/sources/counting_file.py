"""A binary file that counts the bytes read from it (readers report what they read, not what they mapped)."""
from __future__ import annotations

import io
import os
from pathlib import Path


class CountingFile:
    """An unbuffered binary file that counts the bytes actually read from it."""

    def __init__(self, path: Path, parent: CountingFile | None = None) -> None:
        self._f = open(path, "rb", buffering=0)  # noqa: SIM115 - held until close()
        self._parent = parent  # a second handle on the same file adds its bytes to the parent's count
        self.count = 0
        self.size = os.fstat(self._f.fileno()).st_size

    def _add(self, n: int) -> None:
        self.count += n
        if self._parent is not None:
            self._parent._add(n)

    def pread(self, offset: int, n: int) -> bytes:
        """Up to ``n`` bytes at ``offset`` (fewer only at the end of the file)."""
        data = os.pread(self._f.fileno(), n, offset)
        while len(data) < n:
            more = os.pread(self._f.fileno(), n - len(data), offset + len(data))
            if not more:
                break
            data += more
        self._add(len(data))
        return data

    def readinto(self, buf) -> int:
        n = self._f.readinto(buf) or 0
        self._add(n)
        return n

    def close(self) -> None:
        self._f.close()


class RawCounting(io.RawIOBase):
    """Lets io.BufferedReader sit on a CountingFile (so streamed bytes are counted too)."""

    def __init__(self, f: CountingFile) -> None:
        self._cf = f

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        return self._cf.readinto(b)
