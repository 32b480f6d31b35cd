"""faiss indexes over L2-normalised descriptors: exact 'flat' and PCA-reduced 'compact'.

flat:    ``IndexFlatIP`` -- exact inner product (= cosine on normalised descriptors).
compact: ``IndexPreTransform(LinearTransform -> L2 normalisation -> inner index)``; the linear map is a
         PCA (no whitening: see COMPACT_EIGEN_POWER) learned from the map's own descriptors (a subsample, so training stays seconds
         even at 17408-D); the inner index grows with the map: flat below ``IVF_MIN_KEYFRAMES``,
         IVF-Flat beyond, IVF-PQ beyond ``PQ_MIN_KEYFRAMES`` (where a flat IVF would exceed the memory
         budget of ~256 MB per 100k keyframes).

Index files are read with ``faiss.read_index`` only (no pickle).
"""
from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from schemas.errors import InputError
from schemas.map import IndexSpec
from stages.io.atomic import atomic_path

IVF_MIN_KEYFRAMES = 20_000
PQ_MIN_KEYFRAMES = 1_000_000
PCA_TRAIN_MAX = 4096  # descriptors used to learn the whitening (Gram-matrix PCA when < dim)
# Whitening scales component i by (lambda_i + eps)^-1/2. With eps = 0, components that are mostly noise
# get the weight of the strongest ones: on test descriptors whose signal rank was below the kept dimension
# that cost up to 55 points of recall@1 (plain PCA lost none). eps = 1 x the mean kept eigenvalue (a
# shrinkage towards plain PCA) bounded that loss -- but the map's axes are learned from *depth*
# descriptors and searched with *camera* descriptors: on the demo map (274 keyframes, tiny model) revisit
# recall@1 was 0.333 flat, 0.109 whitened to 256-D (eps = 1 x mean), 0.316 with centred plain PCA to 256-D.
# With the final demo model: 0.362 flat, 0.368 / 0.374 / 0.362 with *uncentred* PCA to 256 / 128 / 64-D.
# So compact indexes use uncentred plain PCA (eigen power 0); a whitening is still read from older maps'
# specs (their transform is stored in the index file).
COMPACT_EIGEN_POWER = 0.0
WHITEN_REG = 1.0  # used only when eigen_power < 0


def _faiss():
    import faiss

    return faiss


def normalise(x: np.ndarray) -> np.ndarray:
    """Row-wise L2 normalisation (zero rows stay zero), as contiguous float32."""
    x = np.ascontiguousarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return np.ascontiguousarray(x / np.maximum(n, 1e-12), dtype=np.float32)


def plan_index(kind: str, n_keyframes: int, input_dim: int, compact_dim: int = 256) -> IndexSpec:
    """Decide the index structure for ``n_keyframes`` descriptors of ``input_dim`` (no data needed)."""
    if n_keyframes < 1:
        raise InputError("cannot index an empty map: no keyframes; ingest drives with `modalink ingest` first")
    if kind == "flat":
        return IndexSpec(kind="flat", input_dim=input_dim, dim=input_dim, factory="FlatIP")
    n_train = min(n_keyframes, PCA_TRAIN_MAX)
    # Whitening needs non-zero eigenvalues: never ask for more components than training samples - 1.
    dim = int(max(1, min(compact_dim, input_dim, n_train - 1 if n_train > 1 else 1)))
    nlist = nprobe = pq_m = 0
    inner = "FlatIP"
    if n_keyframes >= IVF_MIN_KEYFRAMES:
        # ~4 sqrt(N) lists, but never fewer than 39 training points per list (faiss' k-means minimum).
        nlist = int(min(4 * math.sqrt(n_keyframes), n_keyframes // 39))
        # IVF-Flat scores the probed lists exactly: 1/32 of them keeps recall@1 within 0.5 point of 1/16 at
        # 100k keyframes, 0.79 ms/query instead of 1.08 (2 cores); PQ's approximate codes need 1/16.
        nprobe = max(8, nlist // 32)
        inner = f"IVF{nlist},Flat"
        if n_keyframes >= PQ_MIN_KEYFRAMES:
            pq_m = next(m for m in (64, 32, 16, 8, 4, 2, 1) if dim % m == 0)
            inner = f"IVF{nlist},PQ{pq_m}"
            nprobe = max(8, nlist // 16)
    pca = "PCAW" if COMPACT_EIGEN_POWER < 0 else "PCA"
    return IndexSpec(kind="compact", input_dim=input_dim, dim=dim, factory=f"{pca}{dim},L2norm,{inner}",
                     nlist=nlist, nprobe=nprobe, pq_m=pq_m, pca_train_samples=n_train, eigen_power=COMPACT_EIGEN_POWER,
                     whiten_reg=WHITEN_REG if COMPACT_EIGEN_POWER < 0 else 0.0)


def build_index(spec: IndexSpec, descriptors: np.ndarray | None = None, *, train_sample: np.ndarray | None = None, seed: int = 0):
    """Create (and train) the faiss index of ``spec``; add ``descriptors`` when given.

    Args:
        spec: from :func:`plan_index`.
        descriptors: (N, input_dim) L2-normalised float32.
        train_sample: descriptors to learn the PCA from (default: a random subsample of ``descriptors``).
    """
    faiss = _faiss()
    if spec.kind == "flat":
        index = faiss.IndexFlatIP(spec.input_dim)
        if descriptors is not None:
            index.add(normalise(descriptors))
        return index
    sample = train_sample if train_sample is not None else descriptors
    if sample is None:
        raise InputError("a compact index needs descriptors to learn its PCA whitening from")
    return build_compact(spec, sample, [descriptors] if descriptors is not None else [], seed=seed)


def pca_whitening(sample: np.ndarray, dim: int, reg: float, power: float = -0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Uncentred PCA (``power`` 0) or centred, regularised PCA whitening learned from ``sample`` (n, D):
    ``(A (dim, D), b (dim,), eigenvalues)``.

    ``y = A x + b`` projects on the top ``dim`` principal axes and scales axis i by
    ``(lambda_i + eps)^power`` with ``eps = reg * mean(lambda_1..dim)`` (``power`` 0: no scaling). When n < D the axes come from the
    n x n Gram matrix (one sgemm + a partial eigh), seconds at 4096 x 17408 where faiss' PCAMatrix took
    minutes and kept all n eigenvectors (285 MB) in the index file.
    """
    from scipy.linalg import eigh

    x = np.asarray(sample, dtype=np.float32)
    n, d_in = x.shape
    # Plain PCA (power 0) is not centred: the axes are the top right singular vectors of the raw unit
    # descriptors, so the map is a rotation + truncation that keeps inner products (and unit norms) of
    # vectors in the kept span. Centring first changed every map vector's norm before the L2
    # normalisation and cost camera queries ~5 points of recall@1 on the demo map (see COMPACT_EIGEN_POWER).
    mean = x.mean(axis=0, dtype=np.float64).astype(np.float32) if power != 0 else np.zeros(d_in, np.float32)
    xc = x - mean
    if n < d_in:
        gram = (xc @ xc.T).astype(np.float64) / n
        lam, u = eigh(gram, subset_by_index=[n - dim, n - 1])
        lam, u = lam[::-1], u[:, ::-1]
        axes = (xc.T @ u.astype(np.float32)) / np.sqrt(np.maximum(lam * n, 1e-30)).astype(np.float32)  # (D, dim)
    else:
        cov = (xc.T @ xc).astype(np.float64) / n
        lam, axes = eigh(cov, subset_by_index=[d_in - dim, d_in - 1])
        lam, axes = lam[::-1], axes[:, ::-1].astype(np.float32)
    lam = np.maximum(lam, 0.0)
    eps = max(reg * float(lam.mean()), 1e-12)
    scale = np.ones_like(lam) if power == 0 else (lam + eps) ** power
    A = (axes.T * scale[:, None].astype(np.float32)).astype(np.float32)
    b = (-(A @ mean)).astype(np.float32)
    return np.ascontiguousarray(A), b, lam


def train_pca(spec: IndexSpec, sample: np.ndarray, seed: int = 0):
    """The whitening of ``spec`` as a faiss ``LinearTransform`` learned from ``sample`` (subsampled)."""
    faiss = _faiss()
    sample = normalise(sample)
    if len(sample) > spec.pca_train_samples:
        rng = np.random.default_rng(seed)
        sample = sample[np.sort(rng.choice(len(sample), spec.pca_train_samples, replace=False))]
    A, b, _lam = pca_whitening(sample, spec.dim, spec.whiten_reg, spec.eigen_power)
    lt = faiss.LinearTransform(spec.input_dim, spec.dim, True)
    faiss.copy_array_to_vector(A.reshape(-1), lt.A)
    faiss.copy_array_to_vector(b, lt.b)
    lt.is_trained = True
    return lt


def build_compact(spec: IndexSpec, sample: np.ndarray, chunks, seed: int = 0):
    """Compact index from a PCA training sample and an iterable of descriptor chunks (bounded memory:
    only the reduced ``spec.dim`` vectors of all chunks are held, e.g. 100 MB for 100k x 256)."""
    pca = train_pca(spec, sample, seed)
    reduced = [reduce_descriptors(pca, c) for c in chunks if c is not None and len(c)]
    reduced = np.concatenate(reduced) if reduced else np.zeros((0, spec.dim), np.float32)
    inner = train_inner(spec, reduced, seed)
    if len(reduced):
        inner.add(reduced)
    return assemble_compact(spec, pca, inner)


def reduce_descriptors(pca, descriptors: np.ndarray) -> np.ndarray:
    """What a compact index stores of ``descriptors``: the PCA-reduced, L2-normalised rows."""
    return normalise(pca.apply(normalise(descriptors)))


def train_inner(spec: IndexSpec, reduced: np.ndarray, seed: int = 0):
    """The inner index of a compact ``spec`` (IVF lists trained on ``reduced`` when it has any), empty."""
    faiss = _faiss()
    if not spec.nlist:
        return faiss.IndexFlatIP(spec.dim)
    quantizer = faiss.IndexFlatIP(spec.dim)
    if spec.pq_m:
        inner = faiss.IndexIVFPQ(quantizer, spec.dim, spec.nlist, spec.pq_m, 8, faiss.METRIC_INNER_PRODUCT)
    else:
        inner = faiss.IndexIVFFlat(quantizer, spec.dim, spec.nlist, faiss.METRIC_INNER_PRODUCT)
    inner.own_fields = True
    quantizer.this.disown()
    inner.nprobe = spec.nprobe
    if len(reduced) < spec.nlist:
        raise InputError(f"an IVF index with {spec.nlist} lists needs at least that many descriptors, got {len(reduced)}")
    rng = np.random.default_rng(seed)
    take = min(len(reduced), 50 * spec.nlist)  # k-means wants ~39+ points per list; more adds little
    inner.train(reduced[np.sort(rng.choice(len(reduced), take, replace=False))])
    return inner


def assemble_compact(spec: IndexSpec, pca, inner):
    """``IndexPreTransform(pca -> L2 normalisation -> inner)`` owning its parts."""
    faiss = _faiss()
    norm = faiss.NormalizationTransform(spec.dim, 2.0)
    index = faiss.IndexPreTransform(inner)
    index.prepend_transform(norm)
    index.prepend_transform(pca)
    index.own_fields = True
    for obj in (inner, pca, norm):
        obj.this.disown()
    index.ntotal = inner.ntotal  # vectors were added to the inner index already transformed
    index.is_trained = True
    return index


def set_search_params(index, spec: IndexSpec) -> None:
    """Re-apply search-time parameters (nprobe) that a read index does not carry."""
    if spec.nlist:
        faiss = _faiss()
        faiss.extract_index_ivf(index).nprobe = spec.nprobe


def search(index, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` (scores, ids) per query, best first; ids are map rows (-1 where fewer than k exist)."""
    k = int(max(1, min(k, index.ntotal)))
    scores, ids = index.search(normalise(queries), k)
    return scores, ids


def save_index(index, path: Path) -> None:
    """Write the index atomically (temp file, fsync, rename)."""
    faiss = _faiss()
    with atomic_path(Path(path)) as tmp:
        faiss.write_index(index, str(tmp))


def load_index(path: Path, spec: IndexSpec | None = None):
    """Read an index with ``faiss.read_index`` (no pickle) and re-apply the spec's search parameters."""
    faiss = _faiss()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: map index file missing; rebuild the map with `modalink build-map`")
    try:
        index = faiss.read_index(str(path))
    except RuntimeError as exc:
        raise InputError(f"{path}: not a readable faiss index ({str(exc).splitlines()[0][:120]}); rebuild the map") from None
    if spec is not None:
        if index.d != spec.input_dim:
            raise InputError(f"{path}: index dimension {index.d} != manifest's {spec.input_dim}; the map is corrupt, rebuild it")
        set_search_params(index, spec)
    return index


def index_bytes(index) -> int:
    """Serialized size of the index in bytes (its RAM footprint to within a few KB). Copies the index:
    for huge flat indexes use ``ntotal * d * 4`` instead."""
    faiss = _faiss()
    return int(faiss.serialize_index(index).nbytes)


def spec_dict(spec: IndexSpec) -> dict:
    """The spec as a manifest table."""
    return asdict(spec)
