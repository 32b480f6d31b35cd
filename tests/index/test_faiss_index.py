"""faiss index round trips: flat = brute-force numpy exactly; compact recall measured against flat."""
from __future__ import annotations

import numpy as np
import pytest

from schemas.errors import InputError
from stages.index.faiss_index import build_index, load_index, normalise, plan_index, save_index, search


def _structured(n: int, dim: int, rank: int, seed: int, noise: float = 0.5):
    """Clustered low-rank descriptors + isotropic noise (what NetVLAD descriptors roughly look like)."""
    rng = np.random.default_rng(seed)
    basis = rng.standard_normal((rank, dim)).astype(np.float32)
    z = rng.standard_normal((n, rank)).astype(np.float32) * (np.arange(1, rank + 1) ** -0.5).astype(np.float32)
    x = normalise(z @ basis + noise * rng.standard_normal((n, dim)).astype(np.float32))
    zq = z + 0.15 * rng.standard_normal(z.shape).astype(np.float32) * (np.arange(1, rank + 1) ** -0.5).astype(np.float32)
    q = normalise(zq @ basis + noise * rng.standard_normal((n, dim)).astype(np.float32))
    return x, q


def test_flat_matches_brute_force_and_round_trips(tmp_path):
    x, q = _structured(500, 128, 16, seed=1)
    spec = plan_index("flat", len(x), 128)
    assert (spec.kind, spec.dim, spec.factory) == ("flat", 128, "FlatIP")
    index = build_index(spec, x)
    scores, ids = search(index, q[:100], 5)
    brute = q[:100] @ x.T
    assert np.array_equal(ids[:, 0], brute.argmax(1))
    np.testing.assert_allclose(scores[:, 0], brute.max(1), rtol=1e-5)
    save_index(index, tmp_path / "index.faiss")
    scores2, ids2 = search(load_index(tmp_path / "index.faiss", spec), q[:100], 5)
    assert np.array_equal(ids, ids2) and np.array_equal(scores, scores2)


def test_compact_recall_close_to_flat_and_round_trips(tmp_path):
    x, q = _structured(3000, 512, 32, seed=2)
    truth = np.arange(len(q))
    flat = build_index(plan_index("flat", len(x), 512), x)
    spec = plan_index("compact", len(x), 512, compact_dim=64)
    assert (spec.dim, spec.nlist, spec.pca_train_samples, spec.eigen_power) == (64, 0, 3000, 0.0)  # plain PCA
    compact = build_index(spec, x)
    r_flat = float((search(flat, q, 1)[1][:, 0] == truth).mean())
    r_compact = float((search(compact, q, 1)[1][:, 0] == truth).mean())
    assert r_flat > 0.9
    assert r_compact >= r_flat - 0.02, (r_flat, r_compact)
    save_index(compact, tmp_path / "c.faiss")
    again = load_index(tmp_path / "c.faiss", spec)
    assert np.array_equal(search(again, q[:50], 3)[1], search(compact, q[:50], 3)[1])


def test_plan_grows_with_map_size():
    assert plan_index("compact", 10, 1280, 256).dim == 9  # never more components than samples - 1
    big = plan_index("compact", 100_000, 17408, 256)
    assert (big.dim, big.nlist, big.pq_m, big.pca_train_samples) == (256, 1264, 0, 4096)
    assert big.factory == "PCA256,L2norm,IVF1264,Flat" and big.nprobe == 1264 // 32  # exact lists: 1/32 probed
    huge = plan_index("compact", 2_000_000, 17408, 256)
    assert (huge.pq_m, huge.nlist, huge.nprobe) == (64, 5656, 5656 // 16)  # PQ codes: 1/16 probed


def test_ivf_compact_keeps_nprobe_after_reload(tmp_path, monkeypatch):
    import faiss

    import stages.index.faiss_index as fi

    monkeypatch.setattr(fi, "IVF_MIN_KEYFRAMES", 1000)
    x, q = _structured(2000, 64, 32, seed=3)
    spec = plan_index("compact", len(x), 64, compact_dim=32)
    assert spec.nlist == 2000 // 39 and spec.nprobe == 8
    index = build_index(spec, x)
    save_index(index, tmp_path / "ivf.faiss")
    again = load_index(tmp_path / "ivf.faiss", spec)
    assert faiss.extract_index_ivf(again).nprobe == 8
    r = float((search(again, q, 1)[1][:, 0] == np.arange(2000)).mean())
    assert r > 0.85


def test_errors_are_clear(tmp_path):
    with pytest.raises(InputError, match="cannot index an empty map"):
        plan_index("flat", 0, 8)
    bad = tmp_path / "index.faiss"
    bad.write_bytes(b"not an index")
    with pytest.raises(InputError, match="not a readable faiss index"):
        load_index(bad)
    with pytest.raises(InputError, match="map index file missing"):
        load_index(tmp_path / "nope.faiss")


def test_whitening_gives_the_regularised_identity_covariance():
    from stages.index.faiss_index import pca_whitening

    for n, d in ((300, 100), (80, 200)):  # covariance path and Gram path
        x, _ = _structured(n, d, 40, seed=4)
        A, b, lam = pca_whitening(x, 20, reg=1.0)
        y = x @ A.T + b
        np.testing.assert_allclose(y.mean(0), 0.0, atol=1e-5)
        cov = (y.T @ y) / n
        eps = lam.mean()
        np.testing.assert_allclose(cov, np.diag(lam / (lam + eps)), atol=2e-4)
        assert np.all(np.diff(lam) <= 1e-9)  # eigenvalues sorted, largest first
