"""The spatial grid returns exactly the views in a disk; the scorer gives the faiss index's own scores."""
from __future__ import annotations

import numpy as np
import pytest

from stages.index.faiss_index import build_index, normalise, plan_index
from stages.index.spatial import SpatialGrid, ViewScorer


@pytest.mark.parametrize("cell", [7.0, 50.0, 400.0])
def test_grid_within_equals_brute_force(cell):
    rng = np.random.default_rng(1)
    xy = rng.uniform(-3000, 3000, (20_000, 2))
    grid = SpatialGrid(xy, cell)
    for c, r in [((0, 0), 50.0), ((-2999, 2999), 120.0), ((1234.5, -77.0), 5.0), ((9000, 9000), 50.0)]:
        want = np.flatnonzero(((xy - c) ** 2).sum(1) <= r * r)
        np.testing.assert_array_equal(grid.within(c, r), want)
    assert grid.nbytes < 20_000 * 40


def test_scorer_matches_flat_and_compact_search():
    rng = np.random.default_rng(2)
    x = normalise(rng.standard_normal((3000, 64)).astype(np.float32))
    q = normalise(x[:5] + 0.3 * rng.standard_normal((5, 64)).astype(np.float32))
    for kind in ("flat", "compact"):
        spec = plan_index(kind, len(x), 64, compact_dim=32)
        index = build_index(spec, x)
        s_glob, i_glob = index.search(q, 10)
        scorer = ViewScorer(index)
        qt = scorer.transform(q)
        for n in range(5):
            np.testing.assert_allclose(scorer.score(qt[n], i_glob[n]), s_glob[n], atol=1e-4)
