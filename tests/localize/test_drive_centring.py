"""Centred search: a flat map's rows minus their mean, a drive's queries minus theirs (stages/index/centred.py,
stages/localize/centring.py), on synthetic descriptors with a known modality and lighting offset."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from schemas.config import LocalizeConfig
from schemas.errors import ConfigError
from schemas.map import MapManifest
from stages.index.centred import CentredIndex
from stages.index.faiss_index import build_index, normalise, plan_index
from stages.index.loaded import LoadedMap
from stages.localize.centring import choose_centring, descriptor_buffer, drive_mean
from stages.localize.prior import QueryPrior
from stages.localize.run import search_drive


def _map(desc: np.ndarray, kind: str = "flat") -> LoadedMap:
    n, dim = desc.shape
    spec = plan_index(kind, n, dim, 16)
    index = build_index(spec, desc)
    m = MapManifest(name="m", version="v0001", created_utc="", model_name="m", model_checksum="x", model_config={},
                    preset="", descriptor_dim=dim, index={}, keyframe_count=n, drives=["d0"], world_frame="map", fov={},
                    shard_sets={}, shard_set_sha256={}, fingerprint="")
    pose = np.zeros((n, 7))
    pose[:, 0] = 5.0 * np.arange(n)
    pose[:, 6] = 1.0
    return LoadedMap(folder=Path("."), manifest=m, spec=spec, index=index, drive=np.array(["d0"] * n, object),
                     keyframe_index=np.arange(n, dtype=np.int32), stamp_ns=np.arange(n, dtype=np.int64), pose=pose)


def _offset_world(seed: int, n: int = 300, dim: int = 64, offset: float = 5.0, noise: float = 1.0):
    """Places P; map rows = P + a depth offset, queries = P + noise + a camera (and lighting) offset."""
    rng = np.random.default_rng(seed)
    places = rng.standard_normal((n, dim)).astype(np.float32) / np.sqrt(dim)
    depth_dir = normalise(rng.standard_normal((1, dim)).astype(np.float32))[0]
    cam_dir = normalise(rng.standard_normal((1, dim)).astype(np.float32))[0]
    rows = normalise(places + offset * depth_dir)
    truth = rng.permutation(n)[:200]
    noisy = places[truth] + noise * rng.standard_normal((len(truth), dim)).astype(np.float32) / np.sqrt(dim)
    queries = normalise(noisy + offset * cam_dir)
    return rows, queries, truth


def test_centred_scores_are_cosines_of_centred_descriptors_and_the_stored_index_is_unchanged():
    rows, queries, _ = _offset_world(0)
    lmap = _map(rows)
    raw_before = lmap.search(queries, 5)
    c = lmap.centred_index()
    np.testing.assert_allclose(c.row_mean, rows.mean(0), atol=1e-6)
    q = CentredIndex.queries(queries, queries.mean(0))
    s, i = lmap.search(q, 5, centred=True)
    ref = normalise(queries - queries.mean(0)) @ normalise(rows - rows.mean(0)).T
    np.testing.assert_array_equal(i[:, 0], ref.argmax(1))
    np.testing.assert_allclose(s, np.take_along_axis(ref, i, 1), atol=2e-6)
    raw_after = lmap.search(queries, 5)
    np.testing.assert_array_equal(raw_before[1], raw_after[1])
    np.testing.assert_allclose(raw_after[0], np.take_along_axis(queries @ rows.T, raw_after[1], 1), atol=2e-6)
    assert lmap.centred_index() is c  # built once


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_centring_recovers_matches_that_a_shared_offset_hides(seed):
    # Measured over seeds 0-19: raw recall@1 0.03-0.15, centred 1.00 (offset 3: raw 0.14-0.42).
    rows, queries, truth = _offset_world(seed)
    lmap = _map(rows)
    raw = lmap.search(queries, 1)[1][:, 0]
    cen = lmap.search(CentredIndex.queries(queries, drive_mean(queries)), 1, centred=True)[1][:, 0]
    assert (raw == truth).mean() < 0.3
    assert (cen == truth).mean() > 0.95


def test_search_drive_centres_the_gated_search_too():
    rows, queries, truth = _offset_world(5)
    lmap = _map(rows)
    n = len(queries)
    prior = QueryPrior(xyz=lmap.positions[truth] + [2.0, 0, 0], radius_m=np.full(n, 30.0), usable=np.ones(n, bool),
                       scale_m=np.full(n, 10.0))
    batches = [queries[s:s + 64] for s in range(0, n, 64)]  # several batches: one drive mean
    s, i, gated = search_drive(lmap, batches, 10, prior, drive_mean(queries))
    q = normalise(queries - queries.mean(0))
    ref = q @ normalise(rows - rows.mean(0)).T
    np.testing.assert_array_equal(i[:, 0], ref.argmax(1))
    g_s, g_i = gated
    near = np.abs(lmap.positions[:, 0][None] - prior.xyz[:, :1]) <= 30.0
    best = np.where(near, ref, -np.inf).argmax(1)
    np.testing.assert_array_equal(g_i[:, 0], best)
    np.testing.assert_allclose(g_s[:, 0], ref[np.arange(n), best], atol=2e-6)
    s0, i0, _ = search_drive(lmap, batches, 10)
    np.testing.assert_array_equal(i0[:, 0], (queries @ rows.T).argmax(1))


def test_choice_follows_the_drive_span_the_map_kind_and_the_switch():
    rows, _, _ = _offset_world(0, n=200)
    flat, compact = _map(rows), _map(rows, "compact")
    stamps = np.arange(0, 121) * 500_000_000  # 60 s at 2 Hz
    assert choose_centring(stamps, flat, True, 60.0).centred
    short_map = _map(rows)
    short = choose_centring(stamps[:-1], short_map, True, 60.0)
    assert not short.centred and short.reason == "short drive" and short.span_s == pytest.approx(59.5)
    assert short_map._centred is False  # a drive that is not centred does not build the centred rows
    assert choose_centring(stamps[:1], flat, True, 0.0).reason == "short drive"  # one image: no mean
    assert choose_centring(stamps, flat, False, 60.0).reason == "off"
    assert choose_centring(stamps, flat, True, 60.0, gnss_prior=True).reason == "GNSS prior"
    assert compact.centred_index() is None
    assert choose_centring(stamps, compact, True, 60.0).reason == "compact map"


def test_descriptor_buffer_spills_to_a_memory_mapped_file(monkeypatch):
    import stages.localize.centring as centring

    monkeypatch.setattr(centring, "IN_MEMORY_BYTES", 1000)
    with descriptor_buffer(100, 8) as buf:
        assert isinstance(buf, np.memmap) and buf.shape == (100, 8)
        buf[:] = np.arange(800, dtype=np.float32).reshape(100, 8)
        np.testing.assert_allclose(drive_mean(buf, block=7), np.arange(800).reshape(100, 8).mean(0))
        path = Path(buf.filename)
    assert not path.exists()
    with descriptor_buffer(10, 8) as buf:
        assert not isinstance(buf, np.memmap)


def test_config_refuses_a_negative_span():
    with pytest.raises(ConfigError, match="drive_centring_min_s"):
        LocalizeConfig(drive_centring_min_s=-1.0)
