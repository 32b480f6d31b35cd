"""Depth completion along image columns (paper section III-A, eq. 2), vectorised numpy."""
from __future__ import annotations

import numpy as np

from schemas.shard import MASK_EMPTY, MASK_INTERPOLATED, MASK_MEASURED

assert MASK_EMPTY == 0  # the mask is built arithmetically below: measured + interpolated, 0 elsewhere


def _pack(depth_bits: np.ndarray, row_word: np.ndarray) -> np.ndarray:
    """One int64 per pixel: high word the row index, low word the float32 depth bits (little-endian)."""
    h, w = depth_bits.shape
    pair = np.empty((h, w, 2), dtype=np.int32)
    pair[..., 0] = depth_bits
    pair[..., 1] = row_word
    return pair.view(np.int64).reshape(h, w)


def _unpack(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`_pack`: (depth float32, row int32), both contiguous."""
    h, w = key.shape
    pair = key.view(np.int32).reshape(h, w, 2)
    return np.ascontiguousarray(pair[..., 0]).view(np.float32), np.ascontiguousarray(pair[..., 1])


def _running(key: np.ndarray, op: np.ufunc, reverse: bool) -> None:
    """In place running ``op`` down (or up) the rows, each step vectorised over all columns.

    Measured 2x faster here than ``op.accumulate(axis=0)`` (which walks the array column-strided).
    """
    h = key.shape[0]
    if reverse:
        for r in range(h - 2, -1, -1):
            op(key[r + 1], key[r], out=key[r])
    else:
        for r in range(1, h):
            op(key[r - 1], key[r], out=key[r])


def complete_depth(depth_m: np.ndarray, search_px: int, sigma_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Fill empty pixels from the nearest valid pixels above and below in the same column (eq. 2).

    For an empty pixel whose nearest valid pixel above is ``i`` rows away (depth ``D_above``) and
    nearest valid pixel below is ``j`` rows away (``D_below``), both with ``i, j <= search_px``:

        D = (j * D_above + i * D_below) / (i + j)

    i.e. each neighbour is weighted by the distance to the OTHER one, so the nearer neighbour counts
    more (the paper's ``(j D(u+i) + i D(u-j)) / (i+j)``). If ``|D_above - D_below| > sigma_m`` the pixel
    straddles an occlusion edge and gets the smaller, foreground depth instead. Pixels lacking either
    neighbour within range stay empty; measured pixels are returned unchanged.

    Args:
        depth_m: (H, W) float32 sparse depth, 0 (or negative) = empty; no NaN.
        search_px: how many rows up and down a neighbour may be.
        sigma_m: occlusion threshold in metres.

    Returns:
        ``(depth_m, mask)``: completed (H, W) float32 depth and uint8 mask with ``MASK_EMPTY``,
        ``MASK_MEASURED`` or ``MASK_INTERPOLATED``.
    """
    d = np.maximum(np.asarray(depth_m, dtype=np.float32), np.float32(0.0))
    h, w = d.shape
    valid = d > 0
    rows = np.arange(h, dtype=np.int32)[:, None]
    # Running max of (row, depth) keys from the top gives, at every pixel, the row and depth of the
    # nearest valid pixel at or above it; running min from the bottom the one at or below. Empty
    # pixels carry a sentinel row far enough out of the image that it never passes the range test.
    none_above, none_below = -(search_px + 2), h + search_px + 2
    bits = d.view(np.int32)
    key_above = _pack(bits, valid * (rows - none_above) + none_above)
    key_below = _pack(bits, valid * (rows - none_below) + none_below)
    _running(key_above, np.maximum, reverse=False)
    _running(key_below, np.minimum, reverse=True)
    d_above, row_above = _unpack(key_above)
    d_below, row_below = _unpack(key_below)
    i = rows - row_above  # rows up to the neighbour above
    j = row_below - rows  # rows down to the neighbour below
    fill = (i <= search_px) & (j <= search_px) & ~valid
    fi, fj = i.astype(np.float32), j.astype(np.float32)
    den = fi + fj
    np.maximum(den, 1, out=den)  # measured pixels have i = j = 0; their value is discarded below
    value = (fj * d_above + fi * d_below) / den
    edge = np.abs(d_above - d_below) > sigma_m
    # Select by multiplying with 0/1 masks: exact for finite values and faster than np.where here.
    value = np.minimum(d_above, d_below) * edge + value * ~edge
    out = d + value * fill
    mask = valid.view(np.uint8) * np.uint8(MASK_MEASURED) + fill.view(np.uint8) * np.uint8(MASK_INTERPOLATED)
    return out, mask
