"""Input fingerprints for the shard-set manifest: what makes a rerun a no-op.

Hashing a multi-GB log in full would cost more than ingesting it (ingest reads about a third of an
indexed MCAP), so a log file is fingerprinted by its size plus the SHA-256 of its first and last 4 MiB;
a folder (ROS 2 bag, KITTI drive) by the sorted list of its files with their sizes plus the same sample
hash of each file that is not a per-frame data file.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

SAMPLE_BYTES = 4 << 20


def file_fingerprint(path: Path) -> dict:
    """{name, size, sample_sha256} of one file (head + tail sample, see module docstring)."""
    size = path.stat().st_size
    h = hashlib.sha256(str(size).encode())
    with open(path, "rb") as fh:
        h.update(fh.read(SAMPLE_BYTES))
        if size > 2 * SAMPLE_BYTES:
            fh.seek(size - SAMPLE_BYTES)
            h.update(fh.read(SAMPLE_BYTES))
        elif size > SAMPLE_BYTES:
            h.update(fh.read())
    return {"name": path.name, "size": size, "sample_sha256": h.hexdigest()}


def log_fingerprint(path: Path) -> dict:
    """Fingerprint of a log file or log folder; stable across copies (no mtimes, no absolute paths)."""
    path = Path(path)
    if path.is_file():
        return file_fingerprint(path)
    h = hashlib.sha256()
    total = 0
    for p in sorted(q for q in path.rglob("*") if q.is_file()):
        rel = p.relative_to(path).as_posix()
        size = p.stat().st_size
        total += size
        h.update(f"{rel}\0{size}\n".encode())
        if p.suffix in (".yaml", ".txt", ".db3", ".mcap") and size < (64 << 20):
            h.update(file_fingerprint(p)["sample_sha256"].encode())
    return {"name": path.name, "size": total, "sample_sha256": h.hexdigest()}
