"""Large-map figures with the GNSS prior: the same 1M-structure index and distractors as
``stages.bench.large_map.real_map_recall``, each distractor given a place in a city around the map.

Distractor positions: a Manhattan street grid (blocks of ``block_m``, a view every ``spacing_m`` along
each street, +-3 m across it) over a square just large enough to hold them all, centred on the real map
(1M views at 5 m on 100 m blocks: ~16 x 16 km, a city). Query GNSS: the query's true position plus the
simulator's error model (``stages.simulate.gnss``: slow bias of ``noise_m`` RMS, multipath jumps), one
fix per query, 1 s apart. The gated search is the product's (``stages.localize.prior``).
"""
from __future__ import annotations

import time

import numpy as np

from stages.localize.prior import GatedIndex, PriorParams, QueryPrior, fuse, gate_rejected


def city_positions(n: int, center_xy: np.ndarray, rng: np.random.Generator, block_m: float = 100.0,
                   spacing_m: float = 5.0) -> np.ndarray:
    """(n, 3) positions on a street grid around ``center_xy`` (z = 0)."""
    side = float(np.sqrt(n * spacing_m * block_m / 2.0))
    along = rng.uniform(-side / 2, side / 2, n)
    street = (rng.integers(0, int(side // block_m) + 1, n) * block_m - side / 2) + rng.uniform(-3, 3, n)
    east_west = rng.random(n) < 0.5
    x = np.where(east_west, along, street) + center_xy[0]
    y = np.where(east_west, street, along) + center_xy[1]
    return np.stack([x, y, np.zeros(n)], axis=1)


def simulated_fixes(true_xyz: np.ndarray, noise_m: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(Q, 3) GNSS positions and (Q,) reported sigmas for queries 1 s apart."""
    from stages.simulate.gnss import GnssError

    g = GnssError(noise_m, np.random.default_rng(seed))
    out = [g.step(float(t)) for t in range(len(true_xyz))]
    err = np.array([e for e, _ in out])
    return true_xyz + err, np.array([s for _, s in out])


def prior_figures(inner, z_q: np.ndarray, query_xyz: np.ndarray, all_xyz: np.ndarray, n_real: int, radius_m: float,
                  noise_m: float = 5.0, params: PriorParams = PriorParams(), k: int = 100, seed: int = 0) -> dict:
    """recall@1 with the prior over an index holding the real map (ids < n_real) and distractors; timings."""
    faiss_threads = _threads()
    t = time.perf_counter()
    gated = GatedIndex(inner, all_xyz, cell_m=params.radius_m)
    grid_s = time.perf_counter() - t
    fix, sigma = simulated_fixes(query_xyz, noise_m, seed)
    prior = QueryPrior(xyz=fix, radius_m=np.maximum(params.radius_m, params.sigma_k * sigma), usable=np.ones(len(fix), bool))
    g_scores, g_ids = inner.search(np.ascontiguousarray(z_q, np.float32), k)
    times = []
    gated_s = np.full((len(z_q), k), -np.inf, np.float32)
    gated_i = np.full((len(z_q), k), -1, np.int64)
    cands = []
    for n in range(len(z_q)):
        t = time.perf_counter()
        s, i = gated.search(z_q[n:n + 1], fix[n:n + 1], prior.radius_m[n:n + 1], k)
        times.append(time.perf_counter() - t)
        gated_s[n], gated_i[n] = s[0], i[0]
        cands.append(len(gated.grid.within(fix[n], prior.radius_m[n])))
    use = ~gate_rejected(g_scores, gated_s, params)
    f_s, f_i = fuse(g_scores, g_ids, gated_s, gated_i, all_xyz, prior, use, params, k)

    def recall(ids):
        top = ids[:, 0]
        ok = (top >= 0) & (top < n_real)
        hit = np.zeros(len(top), bool)
        hit[ok] = np.linalg.norm(all_xyz[top[ok]] - query_xyz[ok], axis=1) <= radius_m
        return float(hit.mean())

    gnss_err = np.linalg.norm(fix[:, :2] - query_xyz[:, :2], axis=1)
    ms = np.asarray(times) * 1e3
    return {"gnss_noise_m": noise_m, "gate_radius_m_median": float(np.median(prior.radius_m)),
            "gnss_median_error_m": float(np.median(gnss_err)), "gnss_max_error_m": float(gnss_err.max()),
            "recall_at_1_with_prior": recall(f_i), "recall_at_1_gated_only": recall(gated_i),
            "recall_at_1_without_prior": recall(g_ids), "recall_at_1_gnss_only": float((gnss_err <= radius_m).mean()),
            "prior_used_share": float(use.mean()), "candidates_per_gate_median": float(np.median(cands)),
            "gated_search_p50_ms": float(np.median(ms)), "gated_search_p95_ms": float(np.percentile(ms, 95)),
            "grid_build_s": grid_s, "grid_mb": gated.grid.nbytes / 1e6, "direct_map_mb": 8 * inner.ntotal / 1e6,
            "threads": faiss_threads}


def _threads() -> int:
    import faiss

    return int(faiss.omp_get_max_threads())
