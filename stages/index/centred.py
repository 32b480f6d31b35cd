"""A flat map's rows centred by their mean, searched with queries centred by their drive's mean.

Why: every camera descriptor of a drive shares a component that says "camera image, in this drive's
light" and every depth descriptor one that says "depth image"; neither tells places apart, and both take
up part of the cosine between a camera image and the depth image of its place. With ``mu_map`` the mean
of the map's rows and ``mu_q`` the mean of one drive's query descriptors, the centred score is

    cos(q - mu_q, d - mu_map)

held as a second flat index of the rows ``normalise(d - mu_map)``. Compact maps keep their stored rows
only: their vectors are PCA-reduced and normalised (PQ-coded at scale), so the map's mean cannot be taken
out of them afterwards; they are searched uncentred.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stages.index.faiss_index import normalise

ROW_BLOCK = 65536  # rows centred at a time: bounded temporary memory on big maps


@dataclass
class CentredIndex:
    """A flat faiss index of the map's centred rows (searched with :meth:`queries`' output)."""

    index: object
    row_mean: np.ndarray  # (D,) the mean of the stored rows, taken out of each

    @staticmethod
    def queries(descriptors: np.ndarray, drive_mean: np.ndarray) -> np.ndarray:
        """(n, D) unit float32 vectors ``normalise(descriptors - drive_mean)`` to search."""
        return normalise(np.asarray(descriptors, np.float32) - np.asarray(drive_mean, np.float32)[None])


def centrable(index) -> bool:
    """Whether a map's faiss ``index`` holds its rows as stored (flat), so that they can be centred."""
    import faiss

    return isinstance(faiss.downcast_index(index), faiss.IndexFlat)


def centred_index(index) -> CentredIndex | None:
    """The :class:`CentredIndex` of an opened flat map's faiss ``index``; None for a compact map."""
    import faiss

    if not centrable(index):
        return None
    flat = faiss.downcast_index(index)
    d, n = int(index.d), int(index.ntotal)
    rows = faiss.rev_swig_ptr(flat.get_xb(), n * d).reshape(n, d)
    mean = rows.mean(axis=0, dtype=np.float64).astype(np.float32)
    out = faiss.IndexFlatIP(d)
    for s in range(0, n, ROW_BLOCK):
        out.add(normalise(rows[s:s + ROW_BLOCK] - mean))
    return CentredIndex(out, mean)
