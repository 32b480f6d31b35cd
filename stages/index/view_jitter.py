"""A map view's descriptor pooled over small turns of its camera.

A camera never looks exactly the way the mapping camera did: lanes, a turn of the wheel, a drive the
other way whose heading differs by a few degrees from the rendered 180 deg view. A view's descriptor is
therefore the weighted mean of the descriptors of its depth image and of depth images rendered
``jitter_deg`` to either side, renormalised:

    d = normalise(1/2 e(D_yaw) + 1/4 e(D_yaw+j) + 1/4 e(D_yaw-j))

The view's own image keeps the largest weight, so the descriptor stays that view's; the turned ones pull
it towards what a slightly turned camera sees. A turned render with fewer than half the own image's
measured pixels (a scan that does not reach there, a keyframe stored without one) is left out and the
weights of the rest renormalised; with none left the row is the view's own descriptor. The map still
holds one row per view (its size does not change); encoding costs three images per view.
"""
from __future__ import annotations

from typing import Iterable, Iterator

import numpy as np

from stages.index.faiss_index import normalise

WEIGHTS = (0.5, 0.25, 0.25)  # the view's own image, then +jitter, -jitter
MIN_FILL = 0.5  # a turned render joins when it has at least this share of the own image's measured pixels
USED_KEY = "_renders_used"  # a batch's metadata entry: per view, which of its renders join the pool


def render_offsets(jitter_deg: float) -> tuple[float, ...]:
    """Yaw offsets (deg) rendered per view, the view's own first: (0,) or (0, +j, -j)."""
    j = float(jitter_deg)
    return (0.0,) if j == 0 else (0.0, j, -j)


def renders_used(depths: list[np.ndarray]) -> list[bool]:
    """Which of one view's renders (its own image first) join its pool (:data:`MIN_FILL`)."""
    own = int(np.count_nonzero(depths[0]))
    return [True] + [int(np.count_nonzero(d)) >= MIN_FILL * own for d in depths[1:]]


def pooled_descriptors(encoded: Iterable[tuple[dict, np.ndarray]], n_renders: int) -> Iterator[tuple[dict, np.ndarray]]:
    """``(meta, (B * n, D))`` descriptors of ``n_renders`` consecutive images per view -> ``(meta, (B, D))``
    unit descriptors pooled with :data:`WEIGHTS` over the renders ``meta[USED_KEY]`` marks (taken out of
    ``meta``); unchanged when ``n_renders`` is 1. A view none of whose turned renders joins keeps its own
    descriptor bit for bit."""
    if n_renders == 1:
        yield from encoded
        return
    base = np.asarray(WEIGHTS[:n_renders], np.float64)
    for meta, d in encoded:
        used = np.asarray(meta.pop(USED_KEY), bool).reshape(-1, n_renders)
        d = np.asarray(d, np.float32).reshape(-1, n_renders, d.shape[-1])
        w = base[None, :] * used
        pooled = normalise(np.einsum("bnd,bn->bd", d.astype(np.float64), w / w.sum(axis=1, keepdims=True)).astype(np.float32))
        alone = used.sum(axis=1) == 1
        pooled[alone] = d[alone, 0]
        yield meta, pooled
