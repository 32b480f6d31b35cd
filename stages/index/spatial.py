"""Search restricted to a place: the map views within a radius of a position, scored exactly.

A city map holds ~10^6 views; the GNSS fix of a query says which few hundred of them can be right.
:class:`SpatialGrid` buckets the views' positions into square cells (sorted cell keys + one id array:
16 bytes per view, no Python objects per cell), so the views in a disk are a few binary searches away.
:class:`ViewScorer` scores those candidates against the query with the vectors the faiss index already
holds (the flat index's descriptors; a compact index's PCA-reduced vectors, PQ-decoded at 1M), so the
gated scores are the global search's scores for the same views and the two can be compared.
"""
from __future__ import annotations

import math

import numpy as np

_OFFSET = 1 << 31  # cell coordinates shifted to non-negative before packing two into one int64


class SpatialGrid:
    """Views' horizontal positions bucketed into ``cell_m`` squares."""

    def __init__(self, xy: np.ndarray, cell_m: float = 50.0):
        xy = np.asarray(xy, np.float64)[:, :2]
        self.cell_m = float(cell_m)
        self.xy = xy.astype(np.float32)
        keys = self._keys(np.floor(xy / self.cell_m).astype(np.int64))
        self.order = np.argsort(keys, kind="stable").astype(np.int64)  # view ids grouped by cell
        sorted_keys = keys[self.order]
        self.cell_keys, self.cell_start = np.unique(sorted_keys, return_index=True)
        self.cell_end = np.append(self.cell_start[1:], len(sorted_keys))

    @staticmethod
    def _keys(ij: np.ndarray) -> np.ndarray:
        return ((ij[..., 0] + _OFFSET) << 32) | (ij[..., 1] + _OFFSET)

    @property
    def nbytes(self) -> int:
        """Memory held (positions, id order, cell tables)."""
        return int(self.xy.nbytes + self.order.nbytes + self.cell_keys.nbytes + self.cell_start.nbytes + self.cell_end.nbytes)

    def within(self, center_xy, radius_m: float) -> np.ndarray:
        """Ids of the views within ``radius_m`` (horizontal) of ``center_xy``, in increasing id order."""
        cx, cy = float(center_xy[0]), float(center_xy[1])
        r = float(radius_m)
        i0, i1 = math.floor((cx - r) / self.cell_m), math.floor((cx + r) / self.cell_m)
        j0, j1 = math.floor((cy - r) / self.cell_m), math.floor((cy + r) / self.cell_m)
        ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1), indexing="ij")
        keys = self._keys(np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.int64))
        pos = np.minimum(np.searchsorted(self.cell_keys, keys), max(len(self.cell_keys) - 1, 0))
        pos = pos[self.cell_keys[pos] == keys] if len(self.cell_keys) else pos[:0]
        if len(pos) == 0:
            return np.zeros(0, np.int64)
        ids = np.concatenate([self.order[s:e] for s, e in zip(self.cell_start[pos], self.cell_end[pos])])
        d2 = ((self.xy[ids] - np.float32([cx, cy])) ** 2).sum(axis=1)
        return np.sort(ids[d2 <= r * r])


class ViewScorer:
    """Inner products of a query with chosen views, from the vectors the faiss index holds."""

    def __init__(self, index):
        import faiss

        self._faiss = faiss
        self.transforms = []
        inner = index
        if isinstance(faiss.downcast_index(index), faiss.IndexPreTransform):
            pre = faiss.downcast_index(index)
            self.transforms = [faiss.downcast_VectorTransform(pre.chain.at(i)) for i in range(pre.chain.size())]
            inner = faiss.downcast_index(pre.index)
        else:
            inner = faiss.downcast_index(index)
        try:
            ivf = faiss.extract_index_ivf(inner)
        except RuntimeError:
            ivf = None
        if ivf is not None:
            ivf.make_direct_map()  # id -> (list, offset): 8 bytes per view, needed to reconstruct by id
        self.inner = inner

    def transform(self, queries: np.ndarray) -> np.ndarray:
        """(Q, D) L2-normalised queries -> the space the index scores in."""
        x = np.ascontiguousarray(queries, np.float32)
        for t in self.transforms:
            x = t.apply(x)
        return x

    def score(self, query_t: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """(len(ids),) scores of one transformed query against views ``ids``."""
        if len(ids) == 0:
            return np.zeros(0, np.float32)
        vecs = self.inner.reconstruct_batch(np.ascontiguousarray(ids, np.int64))
        return vecs @ np.asarray(query_t, np.float32)
