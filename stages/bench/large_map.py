"""Large-map figures: a compact index at 1M keyframes (memory, build time, query latency, ANN recall) and
the recall@1 it costs on a real simulated map.

1M real keyframe descriptors do not exist here, so the database is *drawn*: a Gaussian mixture is fitted
to the PCA-reduced descriptors of a real map (the map's own model on its own shards) and sampled;
without a map, a clustered synthetic mixture stands in (the figures say which). The index is the one
``stages.index.faiss_index.plan_index`` picks for that many keyframes (PCA-reduced, IVF, PQ at 1M),
trained on a sample and filled incrementally in chunks, so memory stays that of the index plus one
chunk. Sampling happens in the PCA space (what the inner IVF/PQ index stores), which keeps drawing
1M vectors cheap; the PCA's own cost (one input_dim x dim product per query) is timed separately.

Everything returns plain dicts of figures; printing is the CLI's job.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.index.faiss_index import build_index, normalise, plan_index

PAPER_DIM = 17408  # 256 * 64 + 16 * 64, the paper preset's descriptor


def _faiss():
    import faiss

    return faiss


@dataclass
class Mixture:
    """A diagonal Gaussian mixture in the whitened descriptor space (samples are L2-normalised)."""

    means: np.ndarray  # (C, d)
    stds: np.ndarray  # (C, d)
    weights: np.ndarray  # (C,)
    source: str

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, d) float32 unit vectors."""
        c = rng.choice(len(self.weights), n, p=self.weights)
        z = self.means[c] + self.stds[c] * rng.standard_normal((n, self.dim), dtype=np.float32)
        return normalise(z)


def fit_mixture(z: np.ndarray, clusters: int = 32, seed: int = 0, source: str = "") -> Mixture:
    """Fit a diagonal GMM (k-means centres, per-cluster variance) to whitened, normalised descriptors."""
    faiss = _faiss()
    z = normalise(z)
    k = int(max(1, min(clusters, len(z) // 8)))
    km = faiss.Kmeans(z.shape[1], k, niter=20, seed=seed, spherical=True, verbose=False)
    km.min_points_per_centroid = 1
    km.train(z)
    _, assign = km.index.search(z, 1)
    assign = assign[:, 0]
    means = km.centroids.astype(np.float32)
    stds = np.empty_like(means)
    weights = np.empty(k, np.float64)
    global_std = z.std(axis=0) + 1e-6
    for c in range(k):
        members = z[assign == c]
        weights[c] = max(len(members), 1)
        # A cluster of one keyframe borrows the map's spread, so samples are not copies of it.
        stds[c] = members.std(axis=0) if len(members) > 1 else global_std
        if len(members):
            means[c] = members.mean(axis=0)
    return Mixture(means, np.maximum(stds, 1e-4).astype(np.float32), weights / weights.sum(), source)


def clustered_synthetic(dim: int = 256, clusters: int = 256, seed: int = 0) -> Mixture:
    """Stand-in without a real map: random cluster centres, power-law spread (like PCA spectra)."""
    rng = np.random.default_rng(seed)
    means = normalise(rng.standard_normal((clusters, dim)).astype(np.float32))
    spectrum = (1.0 / np.sqrt(np.arange(1, dim + 1))).astype(np.float32)
    stds = np.tile(0.08 * spectrum * np.sqrt(dim) / np.sqrt(spectrum @ spectrum), (clusters, 1))
    return Mixture(means, stds, np.full(clusters, 1.0 / clusters), f"clustered synthetic ({clusters} clusters, {dim}-D)")


def whiten(descriptors: np.ndarray, dim: int):
    """The compact index's own PCA (``stages.index.faiss_index.train_pca``) learned from
    ``descriptors``; returns (the faiss LinearTransform, the reduced unit descriptors)."""
    from stages.index.faiss_index import train_pca

    x = normalise(descriptors)
    spec = plan_index("compact", len(x), x.shape[1], compact_dim=dim)
    lt = train_pca(spec, x)
    return lt, normalise(lt.apply(x))


def _inner_index(spec, train: np.ndarray, niter: int, seed: int):
    """The IVF / IVF-PQ / flat inner index of ``spec`` trained on ``train`` (already PCA-reduced)."""
    faiss = _faiss()
    d = train.shape[1]
    if not spec.nlist:
        return faiss.IndexFlatIP(d)
    quantizer = faiss.IndexFlatIP(d)
    if spec.pq_m:
        inner = faiss.IndexIVFPQ(quantizer, d, spec.nlist, spec.pq_m, 8, faiss.METRIC_INNER_PRODUCT)
        inner.pq.cp.niter = niter
    else:
        inner = faiss.IndexIVFFlat(quantizer, d, spec.nlist, faiss.METRIC_INNER_PRODUCT)
    inner.cp.niter = niter  # bench-sized k-means; the product's build_index uses faiss defaults
    inner.cp.seed = seed
    inner.cp.min_points_per_centroid = 1
    inner.own_fields = True
    quantizer.this.disown()
    inner.train(train)
    inner.nprobe = spec.nprobe
    return inner


def perturb(x: np.ndarray, cosine: float, rng: np.random.Generator) -> np.ndarray:
    """Unit vectors at ``cosine`` (on average, in high dimension) from the unit rows of ``x``."""
    noise = normalise(rng.standard_normal(x.shape, dtype=np.float32))
    noise = normalise(noise - (noise * x).sum(1, keepdims=True) * x)  # orthogonal to x: exact cosine
    t = np.sqrt(1.0 / cosine**2 - 1.0)
    return normalise(x + t * noise)


def _pq_dim(dim: int) -> int:
    """Largest whitened dimension <= dim that 16-byte PQ sub-quantizers divide (faiss needs m | d)."""
    return max(16, dim - dim % 16)


def _latency_ms(index, queries: np.ndarray, threads: int | None) -> dict:
    faiss = _faiss()
    before = faiss.omp_get_max_threads()
    if threads:
        faiss.omp_set_num_threads(threads)
    try:
        index.search(queries[:4], 10)  # warm-up
        times = []
        for q in queries:
            t = time.perf_counter()
            index.search(q[None], 10)
            times.append(time.perf_counter() - t)
        t = time.perf_counter()
        index.search(queries, 10)
        batch = time.perf_counter() - t
    finally:
        faiss.omp_set_num_threads(before)
    ms = np.asarray(times) * 1e3
    return {"p50_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
            "batched_ms_per_query": batch * 1e3 / len(queries)}


def pca_front_end_ms(input_dim: int, dim: int, rng: np.random.Generator, n_queries: int = 50) -> tuple[float, float]:
    """ms per query of the PCA front end (a faiss LinearTransform, the kernel PCAMatrix.apply runs) of
    ``input_dim -> dim``: one query at a time, and per query in one batch."""
    faiss = _faiss()
    lt = faiss.LinearTransform(input_dim, dim, False)
    faiss.copy_array_to_vector((rng.standard_normal(input_dim * dim) / np.sqrt(input_dim)).astype(np.float32), lt.A)
    lt.is_trained = True
    qin = rng.standard_normal((n_queries, input_dim), dtype=np.float32)
    lt.apply(qin[:2])  # warm-up
    t = time.perf_counter()
    for q in qin:
        lt.apply(q[None])
    one_ms = (time.perf_counter() - t) * 1e3 / len(qin)
    t = time.perf_counter()
    lt.apply(qin)
    return one_ms, (time.perf_counter() - t) * 1e3 / len(qin)


def large_map_figures(n_keyframes: int = 1_000_000, mixture: Mixture | None = None, input_dim: int = PAPER_DIM,
                      chunk: int = 50_000, n_queries: int = 200, train_size: int = 65_536, niter: int = 8,
                      query_cosine: float = 0.8, seed: int = 0) -> dict:
    """Build the compact index ``plan_index`` picks for ``n_keyframes`` from mixture samples; time it.

    Args:
        n_keyframes: database size (1M for the issue's figure).
        mixture: the descriptor distribution (default: :func:`clustered_synthetic`).
        input_dim: the model's descriptor size (for the PCA front end's memory and time).
        chunk: descriptors drawn and added per step (incremental build).
        train_size: the sample IVF/PQ are trained on.
        query_cosine: queries are stored keyframes perturbed to this cosine (PCA space), as a camera
            query is a noisy view of its place's keyframe; a fresh mixture sample would have no clear
            nearest neighbour in 256-D and measure nothing useful.
    """
    import psutil

    faiss = _faiss()
    mixture = mixture or clustered_synthetic()
    rng = np.random.default_rng(seed)
    spec = plan_index("compact", n_keyframes, input_dim, compact_dim=mixture.dim)
    if spec.pq_m and mixture.dim % spec.pq_m:
        spec = plan_index("compact", n_keyframes, input_dim, compact_dim=_pq_dim(mixture.dim))
    d = spec.dim
    proc = psutil.Process()
    rss0 = proc.memory_info().rss
    t0 = time.perf_counter()
    train = mixture.sample(min(train_size, n_keyframes), rng)[:, :d]
    inner = _inner_index(spec, normalise(train), niter, seed)
    train_s = time.perf_counter() - t0
    queries = None
    source_id = np.sort(np.random.default_rng(seed + 1).choice(min(chunk, n_keyframes), n_queries, replace=False))
    best_ip = np.full(n_queries, -np.inf, np.float32)
    best_id = np.full(n_queries, -1, np.int64)
    t1 = time.perf_counter()
    gen_s = 0.0
    for start in range(0, n_keyframes, chunk):
        tg = time.perf_counter()
        x = mixture.sample(min(chunk, n_keyframes - start), np.random.default_rng([seed, start]))
        x = normalise(x[:, :d])
        gen_s += time.perf_counter() - tg
        if queries is None:
            queries = perturb(x[source_id], query_cosine, np.random.default_rng(seed + 2))
        inner.add(x)
        # Exact ground truth, streamed: the flat top-1 over everything added so far.
        ip = queries @ x.T
        j = ip.argmax(axis=1)
        better = ip[np.arange(n_queries), j] > best_ip
        best_ip[better] = ip[np.arange(n_queries), j][better]
        best_id[better] = start + j[better]
    add_s = time.perf_counter() - t1 - gen_s
    inner_bytes = int(faiss.serialize_index(inner).nbytes)
    pca_bytes = 4 * input_dim * d + 4 * input_dim  # matrix + mean, float32
    _, ids = inner.search(queries, 10)
    r1 = float((ids[:, 0] == best_id).mean())
    r10 = float((ids == best_id[:, None]).any(axis=1).mean())
    src1 = float((ids[:, 0] == source_id).mean())
    src_exact = float((best_id == source_id).mean())
    lat1 = _latency_ms(inner, queries, threads=1)
    latn = _latency_ms(inner, queries, threads=None)
    pca_ms, pca_batched_ms = pca_front_end_ms(input_dim, d, rng)
    return {
        "keyframes": n_keyframes, "distribution": mixture.source, "index": spec.factory,
        "input_dim": input_dim, "searched_dim": d, "nlist": spec.nlist, "nprobe": spec.nprobe, "pq_bytes_per_vector": spec.pq_m,
        "train_sample": len(train), "kmeans_iterations": niter, "train_s": train_s, "add_s": add_s, "chunk": chunk,
        "index_mb": (inner_bytes + pca_bytes) / 1e6, "index_mb_per_100k": (inner_bytes + pca_bytes) / 1e6 * 1e5 / n_keyframes,
        "pca_front_end_mb": pca_bytes / 1e6, "process_rss_growth_mb": (proc.memory_info().rss - rss0) / 1e6,
        "query_1thread": lat1, "query_all_threads": latn, "pca_transform_ms_per_query": pca_ms, "pca_transform_batched_ms_per_query": pca_batched_ms,
        "ann_recall_at_1_vs_flat": r1, "ann_recall_at_10_vs_flat": r10, "queries": n_queries,
        "query_cosine_to_source": query_cosine, "source_top1_flat": src_exact, "source_top1_index": src1,
    }


@dataclass
class RealMap:
    """A real map's descriptors and positions, and query descriptors with their true positions."""

    map_desc: np.ndarray  # (N, D)
    map_xyz: np.ndarray  # (N, 3)
    query_desc: np.ndarray  # (Q, D)
    query_xyz: np.ndarray  # (Q, 3)
    name: str
    protocol: str  # 'revisit' | 'same-traversal'


def _recall_at1(ids: np.ndarray, real: RealMap, radius_m: float) -> float:
    top = ids[:, 0]
    ok = top >= 0
    hit = np.zeros(len(top), bool)
    hit[ok] = np.linalg.norm(real.map_xyz[top[ok]] - real.query_xyz[ok], axis=1) <= radius_m
    return float(hit.mean())


def real_map_recall(real: RealMap, mixture: Mixture, big_spec_n: int = 1_000_000, radius_m: float = 10.0,
                    train_size: int = 65_536, niter: int = 8, distractors: int = 0, seed: int = 0,
                    gnss_noise_m: float | None = 5.0) -> dict:
    """recall@1 (within ``radius_m``) of real queries: flat vs the product's compact index vs the 1M structure.

    The 1M structure (IVF-PQ as ``plan_index`` picks at ``big_spec_n``) cannot be trained on a few hundred
    keyframes, so it is trained on a sample of ``mixture`` (fitted to this map) and holds the real map;
    with ``distractors`` > 0, that many mixture samples (no pose: a top-1 on one is a miss) are added too,
    and (``gnss_noise_m`` not None) the same queries are searched with a simulated GNSS prior, the
    distractors spread over a city around the map (``stages.bench.large_map_prior``).
    """
    faiss = _faiss()
    n, input_dim = real.map_desc.shape
    flat = build_index(plan_index("flat", n, input_dim), real.map_desc)
    _, ids_flat = flat.search(normalise(real.query_desc), 1)
    compact_spec = plan_index("compact", n, input_dim)
    compact = build_index(compact_spec, real.map_desc)
    _, ids_compact = compact.search(normalise(real.query_desc), 1)
    out = {"map": real.name, "protocol": real.protocol, "map_keyframes": n, "queries": len(real.query_desc),
           "radius_m": radius_m, "recall_at_1_flat": _recall_at1(ids_flat, real, radius_m),
           "recall_at_1_compact": _recall_at1(ids_compact, real, radius_m), "compact_index": compact_spec.factory}
    # The 1M structure over the real map: whitening learned from the map, IVF/PQ from the mixture sample.
    big = plan_index("compact", big_spec_n, input_dim, compact_dim=_pq_dim(mixture.dim))
    pca, z_map = whiten(real.map_desc, mixture.dim)
    z_q = normalise(pca.apply(normalise(real.query_desc)))
    rng = np.random.default_rng(seed)
    inner = _inner_index(big, normalise(mixture.sample(train_size, rng)[:, :big.dim]), niter, seed)
    inner.add(normalise(z_map[:, :big.dim]))
    _, ids_big = inner.search(normalise(z_q[:, :big.dim]), 1)
    out["big_index"] = big.factory
    out["recall_at_1_big_index"] = _recall_at1(ids_big, real, radius_m)
    if distractors:
        for start in range(0, distractors, 50_000):
            x = mixture.sample(min(50_000, distractors - start), np.random.default_rng([seed, 7, start]))
            inner.add(normalise(x[:, :big.dim]))
        _, ids_d = inner.search(normalise(z_q[:, :big.dim]), 1)
        ids_d = np.where(ids_d >= n, -1, ids_d)  # a distractor is no place: a miss
        out["distractors"] = distractors
        out["recall_at_1_big_index_with_distractors"] = _recall_at1(ids_d, real, radius_m)
        if gnss_noise_m is not None:  # the same index and queries, each search gated by a simulated GNSS fix
            from stages.bench.large_map_prior import city_positions, prior_figures

            city = city_positions(distractors, real.map_xyz[:, :2].mean(axis=0), np.random.default_rng([seed, 8]))
            all_xyz = np.concatenate([real.map_xyz, city])
            out["prior"] = prior_figures(inner, normalise(z_q[:, :big.dim]), real.query_xyz, all_xyz, n, radius_m,
                                         noise_m=gnss_noise_m, seed=seed)
            out["prior"]["distractor_area_km"] = float(np.ptp(city[:, 0]) / 1e3)
            out["prior"]["big_index_mb"] = faiss.serialize_index(inner).nbytes / 1e6
    out["recall_loss_points_compact"] = 100 * (out["recall_at_1_flat"] - out["recall_at_1_compact"])
    out["recall_loss_points_big_index"] = 100 * (out["recall_at_1_flat"] - out["recall_at_1_big_index"])
    del faiss
    return out


def true_match_cosine(real: RealMap, dim: int) -> float:
    """Median cosine, in the PCA space, between each query and the map keyframe nearest to it in
    position: how far a real camera query lies from its place (used to set the 1M queries' noise)."""
    pca, z_map = whiten(real.map_desc, dim)
    z_q = normalise(pca.apply(normalise(real.query_desc)))
    nearest = np.linalg.norm(real.query_xyz[:, None, :] - real.map_xyz[None, :, :], axis=2).argmin(axis=1)
    return float(np.median((z_q * z_map[nearest]).sum(axis=1)))


def load_real_map(version_dir: Path, query_shard_dirs: list[Path], model_path: Path, max_queries: int = 500) -> RealMap:
    """A map version's descriptors + positions, and RGB descriptors of query shards encoded by its model.

    ``query_shard_dirs`` are drives not in the map (revisit) or, when empty, the map's own drives
    (the paper's same-traversal protocol: each keyframe's camera image against the depth map).
    """
    from stages.encoder.api import load_encoder
    from stages.index.layout import read_rows
    from stages.index.store import read_manifest
    from stages.shards.codec import decode_png
    from stages.shards.reader import iter_batches, list_parts

    t = read_rows(Path(version_dir), read_manifest(Path(version_dir)), ["x", "y", "z", "descriptor", "drive"])
    dim = t.schema.field("descriptor").type.list_size
    map_desc = t.column("descriptor").combine_chunks().flatten().to_numpy().reshape(-1, dim).astype(np.float32)
    map_xyz = np.stack([t.column(c).to_numpy() for c in ("x", "y", "z")], axis=1)
    enc = load_encoder(model_path)
    rgbs, xyz = [], []
    for folder in query_shard_dirs:
        for batch in iter_batches(list_parts(folder), columns=["rgb_png", "T_world_cam"]):
            for row in batch.to_pylist():
                if len(rgbs) < max_queries:
                    rgbs.append(decode_png(row["rgb_png"], color=True))
                    xyz.append(np.asarray(row["T_world_cam"], np.float64).reshape(4, 4)[:3, 3])
    query_desc = np.concatenate([enc.encode_rgb(np.stack(rgbs[i:i + 16])) for i in range(0, len(rgbs), 16)])
    protocol = "revisit" if set(p.name for p in query_shard_dirs).isdisjoint(set(t.column("drive").to_pylist())) else "same-traversal"
    return RealMap(map_desc, map_xyz, query_desc, np.asarray(xyz), Path(version_dir).parent.name + "@" + Path(version_dir).name, protocol)
