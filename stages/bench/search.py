"""Map search figures: per-query latency, map RAM and recall@1 of flat vs compact indexes.

Synthetic descriptors with the structure of NetVLAD outputs: each keyframe is a point ``z`` of a latent
place space (rank ``rank``, variances decaying as 1/i, as a learned descriptor's spectrum does),
embedded in ``dim`` dimensions by a fixed random basis, plus isotropic noise, L2-normalised. A query is
the same place seen by the other modality: ``z`` moved by a cross-modal gap plus fresh noise. Its
ground truth is the keyframe it came from; a top-1 match counts as correct within 2 keyframes of it on
the same drive (10 m at the 5 m keyframe spacing, the paper's threshold).

Everything is generated in chunks and added in chunks (100k x 17408 float32 is 7 GB); the flat index
at a size is built only when that much memory is available (else the figures say why it was skipped).
"""
from __future__ import annotations

import itertools
import os
import time
from typing import Callable, Iterator

import numpy as np

from stages.index.faiss_index import build_compact, normalise, plan_index


class _Places:
    """Deterministic synthetic descriptor generator (chunked).

    Keyframes come as drives of ``drive_len`` consecutive keyframes whose latent points follow an AR(1)
    walk (``z[k+1] = rho z[k] + sqrt(1 - rho^2) e``): neighbours 5 m apart look alike, as on a real road,
    which is where place recognition errs. Drives are independent.
    """

    def __init__(self, dim: int, rank: int, noise: float, gap: float, seed: int, rho: float = 0.9, drive_len: int = 512):
        rng = np.random.default_rng(seed)
        self.dim, self.rank, self.noise, self.gap, self.seed, self.rho, self.drive_len = dim, rank, noise, gap, seed, rho, drive_len
        self.basis = (rng.standard_normal((rank, dim), dtype=np.float32) / np.sqrt(rank)).astype(np.float32)
        self.scale = (np.arange(1, rank + 1, dtype=np.float32) ** -0.5).astype(np.float32)

    def _drive(self, d: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, 1, d])
        e = rng.standard_normal((self.drive_len, self.rank), dtype=np.float32)
        z = np.empty_like(e)
        z[0] = e[0]
        c = np.float32(np.sqrt(1.0 - self.rho ** 2))
        for k in range(1, self.drive_len):
            z[k] = self.rho * z[k - 1] + c * e[k]
        return z * self.scale

    def latent(self, start: int, n: int) -> np.ndarray:
        first, last = start // self.drive_len, (start + n - 1) // self.drive_len
        z = np.concatenate([self._drive(d) for d in range(first, last + 1)])
        off = start - first * self.drive_len
        return z[off:off + n]

    def embed(self, z: np.ndarray, stream: int, start: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, stream, start])
        # Unit signal variance per coordinate, plus noise of std ``noise`` per coordinate.
        x = (z @ self.basis) * np.float32(np.sqrt(self.rank / float((self.scale ** 2).sum())))
        x += np.float32(self.noise) * rng.standard_normal(x.shape, dtype=np.float32)
        return normalise(x)

    def keyframes(self, n: int, chunk: int) -> Iterator[tuple[int, np.ndarray]]:
        for start in range(0, n, chunk):
            m = min(chunk, n - start)
            yield start, self.embed(self.latent(start, m), 2, start)

    def queries(self, ids: np.ndarray, chunk: int) -> np.ndarray:
        """Queries of keyframes ``ids`` (regenerates their latent points chunk by chunk)."""
        out = np.empty((len(ids), self.dim), np.float32)
        rng = np.random.default_rng([self.seed, 3])
        for start in range(0, int(ids.max()) + 1, chunk):
            sel = np.flatnonzero((ids >= start) & (ids < start + chunk))
            if not len(sel):
                continue
            z = self.latent(start, chunk)[ids[sel] - start]
            z = z + self.gap * rng.standard_normal(z.shape, dtype=np.float32) * self.scale
            out[sel] = self.embed(z, 4, start)
        return out

    def correct(self, found: np.ndarray, truth: np.ndarray, tol: int) -> np.ndarray:
        """Top match on the query's own drive within ``tol`` keyframes (tol 2 = 10 m at 5 m spacing)."""
        same_drive = found // self.drive_len == truth // self.drive_len
        return same_drive & (np.abs(found - truth) <= tol)


def _latency_ms(index, queries: np.ndarray, k: int, repeats: int = 3) -> tuple[float, float]:
    """(median single-query latency, batched ms/query at batch 16), each the median of ``repeats`` passes."""
    singles = []
    for _ in range(repeats):
        t = []
        for q in queries:
            t0 = time.perf_counter()
            index.search(q[None], k)
            t.append(time.perf_counter() - t0)
        singles.append(float(np.median(t)))
    batched = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(0, len(queries), 16):
            index.search(queries[i:i + 16], k)
        batched.append((time.perf_counter() - t0) / len(queries))
    return 1e3 * float(np.median(singles)), 1e3 * float(np.median(batched))


def _available_bytes() -> int:
    import psutil

    return int(psutil.virtual_memory().available)


def _figures_at(n: int, gen, rng: np.random.Generator, compact_dim: int, n_queries: int, chunk: int, seed: int,
                flat: bool, memory_margin_bytes: int, say: Callable[[str], None]) -> dict:
    """Flat and compact figures on one synthetic map of ``n`` keyframes (flat skipped when RAM is short)."""
    import faiss

    dim = gen.dim
    res: dict = {}
    spec = plan_index("compact", n, dim, compact_dim)
    flat_bytes = n * dim * 4
    avail = _available_bytes()
    want_flat = flat and flat_bytes + memory_margin_bytes < avail
    flat_index = faiss.IndexFlatIP(dim) if want_flat else None
    chunks = gen.keyframes(n, chunk)
    first = next(chunks)

    def stream():
        # One pass: each generated chunk goes into the flat index and, reduced, into the compact one.
        for start, x in itertools.chain([first], chunks):
            if flat_index is not None:
                flat_index.add(x)
            say(f"{n}: {start + len(x)}/{n} keyframes")
            yield x

    t0 = time.perf_counter()
    compact = build_compact(spec, first[1], stream(), seed=seed)  # PCA learned from the first chunk
    build_s = time.perf_counter() - t0
    ids = np.sort(rng.choice(n, size=min(n_queries, n), replace=False))
    q = gen.queries(ids, chunk)
    r_c = float(gen.correct(compact.search(q, 1)[1][:, 0], ids, 2).mean())
    lat_c, bat_c = _latency_ms(compact, q, 10)
    comp_bytes = int(faiss.serialize_index(compact).nbytes)
    transform_bytes = 4 * (spec.dim * dim + spec.dim)  # the PCA matrix: fixed, whatever the map size
    per_kf = (comp_bytes - transform_bytes) / n
    res["compact"] = {"structure": spec.factory, "recall_at_1": r_c, "latency_ms": lat_c, "batched_ms_per_query": bat_c,
                      "map_MB": comp_bytes / 1e6, "transform_MB": transform_bytes / 1e6,
                      "MB_per_100k": (transform_bytes + per_kf * 100_000) / 1e6, "build_s": build_s}
    if flat_index is not None:
        r_f = float(gen.correct(flat_index.search(q, 1)[1][:, 0], ids, 2).mean())
        lat_f, bat_f = _latency_ms(flat_index, q[: min(len(q), 50)], 10, repeats=1)
        res["flat"] = {"structure": "FlatIP", "recall_at_1": r_f, "latency_ms": lat_f, "batched_ms_per_query": bat_f,
                       "map_MB": flat_bytes / 1e6}
        res["recall1_loss_points"] = 100.0 * (r_f - r_c)
        del flat_index
    else:
        why = ("not requested" if not flat else f"needs {flat_bytes / 2**30:.1f} GiB + {memory_margin_bytes / 2**30:.0f} GiB "
               f"margin, {avail / 2**30:.1f} GiB available")
        res["flat"] = {"skipped": why, "map_MB": flat_bytes / 1e6}
    return res


def bench_search(
    n_keyframes: tuple[int, ...] = (10_000, 100_000),
    dim: int = 17408,
    compact_dim: int = 256,
    n_queries: int = 200,
    rank: int = 512,
    noise: float = 1.0,
    gap: float = 0.5,
    rho: float = 0.97,
    chunk: int = 4096,
    seed: int = 0,
    memory_margin_bytes: int = 4 << 30,
    flat: bool = True,
    threads: int = 0,
    quick: bool = False,
    on_progress: Callable[[str], None] | None = None,
) -> dict:
    """Figures for flat vs compact search at each map size (see the module docstring for the data).

    Args:
        threads: faiss OpenMP threads (0 = faiss' default, one per core).
        quick: one 10k map and at most 100 queries (what `bench all --quick` runs).
        build_s (in the figures) includes generating the synthetic descriptors.

    Returns:
        ``{"setup": {...}, "<n>": {"flat": {...} | {"skipped": why}, "compact": {...}, "recall1_loss_points": x}}``.
    """
    import faiss

    if quick:
        n_keyframes, n_queries = (10_000,), min(n_queries, 100)
    if threads:
        faiss.omp_set_num_threads(int(threads))
    say = on_progress or (lambda _m: None)
    gen = _Places(dim, rank, noise, gap, seed, rho=rho)
    out: dict = {"setup": {"dim": dim, "compact_dim": compact_dim, "queries": n_queries, "latent_rank": rank,
                           "noise": noise, "cross_modal_gap": gap, "neighbour_correlation": rho,
                           "drive_len": gen.drive_len, "correct": "top-1 on the query's drive within 2 keyframes (10 m)", "faiss_threads": faiss.omp_get_max_threads(),
                           "cpus": os.cpu_count(), "faiss": faiss.__version__,
                           "load_avg_1min": os.getloadavg()[0]}}
    rng = np.random.default_rng(seed)
    for n in n_keyframes:
        out[str(n)] = _figures_at(n, gen, rng, compact_dim, n_queries, chunk, seed, flat, memory_margin_bytes, say)
        say(f"{n}: done")
    return out
