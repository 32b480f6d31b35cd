"""TUM trajectory text: one line per pose, ``timestamp_s tx ty tz qx qy qz qw`` (what evo reads)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from schemas.errors import InputError
from stages.io.atomic import write_bytes_atomic


def tum_text(stamps_ns: np.ndarray, pose_xyzq: np.ndarray) -> str:
    """TUM lines from (N,) int64 stamps and (N, 7) x, y, z, qx, qy, qz, qw (rows with NaN are skipped)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    pose = np.asarray(pose_xyzq, dtype=np.float64).reshape(-1, 7)
    lines = []
    for s, p in zip(stamps, pose):
        if not np.all(np.isfinite(p)):
            continue
        # Seconds from integer ns without going through float64 ns (keeps sub-microsecond stamps exact).
        lines.append(f"{s // 1_000_000_000}.{s % 1_000_000_000:09d} " + " ".join(f"{v:.9g}" for v in p))
    return "\n".join(lines) + ("\n" if lines else "")


def write_tum(path: Path, stamps_ns: np.ndarray, pose_xyzq: np.ndarray) -> int:
    """Write a TUM file atomically; returns the number of poses written."""
    text = tum_text(stamps_ns, pose_xyzq)
    write_bytes_atomic(Path(path), text.encode())
    return text.count("\n")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N,) stamps in seconds and (N, 7) poses from a TUM file ('#' comment lines skipped)."""
    rows = []
    for i, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 8:
            raise InputError(f"{path}:{i}: expected 8 values (timestamp tx ty tz qx qy qz qw), got {len(parts)}")
        rows.append([float(v) for v in parts])
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    return a[:, 0], a[:, 1:]
