"""faiss indexes over L2-normalised descriptors: exact 'flat' and PCA-whitened 'compact'.

flat:    ``IndexFlatIP`` -- exact inner product (= cosine on normalised descriptors).
compact: ``IndexPreTransform(PCAMatrix(eigen_power=-0.5) -> L2 normalisation -> inner index)``. The PCA
         whitening is learned from the map's own descriptors (a subsample, so training stays seconds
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

from schemas.errors import ConfigError, InputError
from schemas.map import IndexSpec
from stages.io.atomic import atomic_path

IVF_MIN_KEYFRAMES = 20_000
PQ_MIN_KEYFRAMES = 1_000_000
PCA_TRAIN_MAX = 4096  # descriptors used to learn the whitening (Gram-matrix PCA when < dim)
# Whitening scales component i by (lambda_i + eps)^-1/2. With eps = 0, components that are mostly noise
# get the weight of the strongest ones: on test descriptors whose signal rank was below the kept dimension
# that cost up to 55 points of recall@1 (plain PCA lost none). eps = 1 x the mean kept eigenvalue (a
# shrinkage towards plain PCA) kept recall equal to flat where rank >= kept dim and bounded the loss
# elsewhere; the value is recorded in the spec (whiten_reg).
WHITEN_REG = 1.0
INDEX_KINDS = ("flat", "compact")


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
    if kind not in INDEX_KINDS:
        raise ConfigError(f"unknown index kind {kind!r}; choose one of: {', '.join(INDEX_KINDS)}")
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
        nprobe = max(8, nlist // 16)
        inner = f"IVF{nlist},Flat"
        if n_keyframes >= PQ_MIN_KEYFRAMES:
            pq_m = next(m for m in (64, 32, 16, 8, 4, 2, 1) if dim % m == 0)
            inner = f"IVF{nlist},PQ{pq_m}"
    return IndexSpec(kind="compact", input_dim=input_dim, dim=dim, factory=f"PCAW{dim},L2norm,{inner}",
                     nlist=nlist, nprobe=nprobe, pq_m=pq_m, pca_train_samples=n_train, eigen_power=-0.5,
                     whiten_reg=WHITEN_REG)


def build_index(spec: IndexSpec, descriptors: np.ndarray | None = None, *, train_sample: np.ndarray | None = None, seed: int = 0):
    """Create (and train) the faiss index of ``spec``; add ``descriptors`` when given.

    Args:
        spec: from :func:`plan_index`.
        descriptors: (N, input_dim) L2-normalised float32; may be added later in chunks with ``index.add``.
        train_sample: descriptors to learn PCA/IVF from (default: a random subsample of ``descriptors``).
    """
    faiss = _faiss()
    if spec.kind == "flat":
        index = faiss.IndexFlatIP(spec.input_dim)
    else:
        sample = train_sample if train_sample is not None else descriptors
        if sample is None:
            raise InputError("a compact index needs descriptors to learn its PCA whitening from")
        sample = normalise(sample)
        rng = np.random.default_rng(seed)
        if len(sample) > spec.pca_train_samples:
            sample = sample[np.sort(rng.choice(len(sample), spec.pca_train_samples, replace=False))]
        pca = faiss.PCAMatrix(spec.input_dim, spec.dim, spec.eigen_power, False)
        pca.train(sample)
        eig = faiss.vector_to_array(pca.eigenvalues)[: spec.dim]
        pca.epsilon = float(max(spec.whiten_reg * float(eig.mean()), 1e-12))
        pca.prepare_Ab()  # recompute the whitening matrix with the regularised eigenvalues
        norm = faiss.NormalizationTransform(spec.dim, 2.0)
        if spec.nlist:
            quantizer = faiss.IndexFlatIP(spec.dim)
            if spec.pq_m:
                inner = faiss.IndexIVFPQ(quantizer, spec.dim, spec.nlist, spec.pq_m, 8, faiss.METRIC_INNER_PRODUCT)
            else:
                inner = faiss.IndexIVFFlat(quantizer, spec.dim, spec.nlist, faiss.METRIC_INNER_PRODUCT)
            inner.own_fields = True
            quantizer.this.disown()
            inner.nprobe = spec.nprobe
        else:
            inner = faiss.IndexFlatIP(spec.dim)
        index = faiss.IndexPreTransform(inner)
        index.prepend_transform(norm)
        index.prepend_transform(pca)
        index.own_fields = True
        inner.this.disown()
        pca.this.disown()
        norm.this.disown()
        if spec.nlist:
            # IVF centroids: train on the whole map when it is not huge (k-means needs ~39 points/list).
            train = descriptors if descriptors is not None and len(descriptors) <= 50 * spec.nlist else None
            if train is None:
                src = descriptors if descriptors is not None else train_sample
                take = min(len(src), 50 * spec.nlist)
                train = src[np.sort(rng.choice(len(src), take, replace=False))]
            index.train(normalise(train))
    if descriptors is not None:
        index.add(normalise(descriptors))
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
    """Serialized size of the index in bytes (what it takes in RAM, to within a few KB)."""
    faiss = _faiss()
    return int(faiss.serialize_index(index).nbytes)


def spec_dict(spec: IndexSpec) -> dict:
    """The spec as a manifest table."""
    return asdict(spec)
