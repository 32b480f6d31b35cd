"""Whether a drive's queries are searched centred (stages/index/centred.py), and their buffer.

The drive's mean descriptor is taken over all its query images, so the images are encoded first and
searched after: a mean over a few images of one street still holds that street, and subtracting it
would take out the very content that tells places apart. Drives shorter than
``localize.drive_centring_min_s`` are therefore searched uncentred.
"""
from __future__ import annotations

import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from stages.index.centred import centrable

IN_MEMORY_BYTES = 1 << 30  # a drive's descriptors above this go to a temporary file (memory-mapped)


@dataclass(frozen=True)
class CentringChoice:
    """One drive's search: centred or not, and why not."""

    centred: bool
    span_s: float  # seconds the drive's query images span
    reason: str = ""  # why uncentred: "off", "GNSS prior", "compact map", "short drive"


def choose_centring(stamps_ns: np.ndarray, lmap, enabled: bool, min_s: float, gnss_prior: bool = False) -> CentringChoice:
    """Centred when enabled, without a GNSS prior, on a flat map, and the queries span at least ``min_s``
    seconds (and two images).

    Not with the prior: its cost and fallback margin are in units of the uncentred scores, and inside
    its gate centring lowered per-image recall@1 on the demo (drive 1 98.0 -> 95.8 %, the reversed drive
    97.5 -> 94.0 %, smoothed unchanged).
    """
    stamps = np.asarray(stamps_ns, np.int64)
    span = float(stamps.max() - stamps.min()) * 1e-9 if len(stamps) > 1 else 0.0
    if not enabled:
        return CentringChoice(False, span, "off")
    if gnss_prior:
        return CentringChoice(False, span, "GNSS prior")
    # the map's kind from its index type: the centred rows are only built for a drive that uses them
    if not centrable(lmap.index):
        return CentringChoice(False, span, "compact map")
    if len(stamps) < 2 or span < min_s:
        return CentringChoice(False, span, "short drive")
    return CentringChoice(True, span)


def drive_mean(descriptors: np.ndarray, block: int = 65536) -> np.ndarray:
    """(D,) float32 mean of (n, D) descriptors, summed in float64 block by block."""
    total = np.zeros(descriptors.shape[1], np.float64)
    for s in range(0, len(descriptors), block):
        total += descriptors[s:s + block].sum(axis=0, dtype=np.float64)
    return (total / max(len(descriptors), 1)).astype(np.float32)


@contextmanager
def descriptor_buffer(n: int, dim: int) -> Iterator[np.ndarray]:
    """An (n, dim) float32 array for a drive's query descriptors: in memory up to 1 GiB, else a
    memory-mapped temporary file (a long drive on the paper preset's 17408-D descriptors: 70 kB a query)."""
    if n * dim * 4 <= IN_MEMORY_BYTES:
        yield np.zeros((n, dim), np.float32)
        return
    with tempfile.TemporaryDirectory(prefix="modalink-queries-") as tmp:
        arr = np.lib.format.open_memmap(Path(tmp) / "descriptors.npy", mode="w+", dtype=np.float32, shape=(n, dim))
        try:
            yield arr
        finally:
            del arr
