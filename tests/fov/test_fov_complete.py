"""Depth completion along columns (paper eq. 2) with the occlusion threshold sigma."""
import numpy as np

from schemas.shard import MASK_EMPTY, MASK_INTERPOLATED, MASK_MEASURED
from stages.fov.complete import complete_depth


def _column(values: dict[int, float], h=8):
    d = np.zeros((h, 1), np.float32)
    for r, v in values.items():
        d[r, 0] = v
    return d


def test_nearer_neighbour_counts_more():
    # Row 3 is 1 row below a 10 m point (row 2) and 3 rows above a 20 m point (row 6):
    # (3 * 10 + 1 * 20) / 4 = 12.5 m.
    depth, mask = complete_depth(_column({2: 10.0, 6: 20.0}), search_px=16, sigma_m=100.0)
    assert depth[3, 0] == 12.5
    np.testing.assert_array_equal(depth[:, 0], [0, 0, 10, 12.5, 15, 17.5, 20, 0])
    np.testing.assert_array_equal(
        mask[:, 0],
        [MASK_EMPTY, MASK_EMPTY, MASK_MEASURED, MASK_INTERPOLATED, MASK_INTERPOLATED, MASK_INTERPOLATED, MASK_MEASURED, MASK_EMPTY],
    )
    assert depth.dtype == np.float32 and mask.dtype == np.uint8
    assert (MASK_EMPTY, MASK_MEASURED, MASK_INTERPOLATED) == (0, 1, 2)


def test_sigma_picks_the_foreground():
    depth, mask = complete_depth(_column({2: 10.0, 6: 20.0}), search_px=16, sigma_m=1.0)
    np.testing.assert_array_equal(depth[:, 0], [0, 0, 10, 10, 10, 10, 20, 0])
    depth, _ = complete_depth(_column({2: 20.0, 6: 10.0}), search_px=16, sigma_m=1.0)
    np.testing.assert_array_equal(depth[:, 0], [0, 0, 20, 10, 10, 10, 10, 0])
    # |difference| exactly sigma is not an edge: interpolated.
    depth, _ = complete_depth(_column({2: 10.0, 4: 11.0}), search_px=16, sigma_m=1.0)
    assert depth[3, 0] == 10.5


def test_out_of_range_neighbours_stay_empty():
    depth, mask = complete_depth(_column({1: 10.0, 5: 20.0}), search_px=2, sigma_m=100.0)
    # Row 2: i=1, j=3 > 2 -> empty; row 3: i=j=2 -> 15; row 4: i=3 -> empty.
    np.testing.assert_array_equal(depth[:, 0], [0, 10, 0, 15, 0, 20, 0, 0])
    np.testing.assert_array_equal(mask[:, 0], [0, 1, 0, 2, 0, 1, 0, 0])
    # Only one neighbour (nothing below / above): stays empty.
    depth, mask = complete_depth(_column({3: 7.0}), search_px=16, sigma_m=1.0)
    np.testing.assert_array_equal(depth[:, 0], [0, 0, 0, 7, 0, 0, 0, 0])


def test_columns_are_independent():
    d = np.zeros((5, 3), np.float32)
    d[0, 0], d[4, 0] = 4.0, 8.0
    d[1, 1] = 6.0  # a lone value next door must not leak sideways
    d[0, 2], d[2, 2] = 2.0, 2.0
    depth, mask = complete_depth(d, search_px=16, sigma_m=10.0)
    np.testing.assert_array_equal(depth, [[4, 0, 2], [5, 6, 2], [6, 0, 2], [7, 0, 0], [8, 0, 0]])
    np.testing.assert_array_equal(mask, [[1, 0, 1], [2, 1, 2], [2, 0, 1], [2, 0, 0], [1, 0, 0]])


def _reference(d, search_px, sigma_m):
    """Pixel-by-pixel eq. 2, for comparison only."""
    h, w = d.shape
    out, mask = d.copy(), (d > 0).astype(np.uint8)
    for c in range(w):
        for r in range(h):
            if d[r, c] > 0:
                continue
            up = [k for k in range(r - 1, max(-1, r - search_px - 1), -1) if d[k, c] > 0]
            down = [k for k in range(r + 1, min(h, r + search_px + 1)) if d[k, c] > 0]
            if not up or not down:
                continue
            i, j = r - up[0], down[0] - r
            a, b = d[up[0], c], d[down[0], c]
            out[r, c] = min(a, b) if abs(a - b) > sigma_m else (j * a + i * b) / (i + j)
            mask[r, c] = 2
    return out, mask


def test_matches_pixelwise_reference():
    rng = np.random.default_rng(7)
    d = np.where(rng.random((40, 30)) < 0.12, rng.uniform(1, 60, (40, 30)), 0).astype(np.float32)
    depth, mask = complete_depth(d, search_px=5, sigma_m=3.0)
    ref_depth, ref_mask = _reference(d.astype(np.float64), 5, 3.0)
    np.testing.assert_array_equal(mask, ref_mask)
    np.testing.assert_allclose(depth, ref_depth, rtol=1e-6)
    np.testing.assert_array_equal(depth[d > 0], d[d > 0])  # measured pixels untouched
