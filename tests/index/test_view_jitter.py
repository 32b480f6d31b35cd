"""A map view's descriptor pooled over renders turned +-jitter: weights by hand, renders that cannot
fill the view left out, the map's manifest and fingerprint."""
from __future__ import annotations

import numpy as np
import pytest

from schemas.config import FovConfig, MapConfig
from schemas.errors import ConfigError
from stages.fov.transform import render_view
from stages.index.build import build_map, open_shard_set
from stages.index.faiss_index import normalise
from stages.index.view_jitter import USED_KEY, WEIGHTS, pooled_descriptors, render_offsets, renders_used
from stages.shards.reader import iter_records, list_parts
from tests.index.test_map_views import FOV, _table, workspace  # noqa: F401  (the street fixture)


def test_pooling_by_hand_and_a_view_alone_keeps_its_own_bits():
    rng = np.random.default_rng(0)
    d = normalise(rng.standard_normal((6, 8)).astype(np.float32))  # two views x three renders
    meta = {"drive": ["a", "a"], USED_KEY: [True, True, True, True, False, False]}
    [(out_meta, pooled)] = list(pooled_descriptors([(meta, d)], 3))
    assert USED_KEY not in out_meta and out_meta["drive"] == ["a", "a"]
    want = normalise((0.5 * d[0] + 0.25 * d[1] + 0.25 * d[2])[None])[0]
    np.testing.assert_allclose(pooled[0], want, atol=1e-6)
    assert np.array_equal(pooled[1], d[3])  # no turned render joined: the view's own descriptor, bit for bit
    # one side only: its weights renormalised (1/2 : 1/4 -> 2/3 : 1/3), the same direction after normalising
    meta = {USED_KEY: [True, False, True]}
    [(_, one)] = list(pooled_descriptors([(meta, d[:3])], 3))
    np.testing.assert_allclose(one[0], normalise((2 * d[0] + d[2])[None])[0], atol=1e-6)
    assert render_offsets(0) == (0.0,) and render_offsets(10) == (0.0, 10.0, -10.0) and WEIGHTS == (0.5, 0.25, 0.25)


def test_a_render_needs_half_the_own_images_pixels():
    own = np.zeros((4, 10))
    own[:, :8] = 5.0  # 32 measured pixels
    half, less = own.copy(), own.copy()
    half[:, 4:] = 0  # 16: joins
    less[:2, 4:] = 0
    less[2:, 3:] = 0  # 8 + 6 = 14: left out
    assert renders_used([own, half, less]) == [True, True, False]
    assert renders_used([np.zeros((4, 10)), np.zeros((4, 10)), own]) == [True, True, True]  # an empty view: all join


def test_build_map_rows_are_the_pooled_renders(workspace):  # noqa: F811
    root, enc = workspace
    sets = [open_shard_set("d360", root / "shards" / "d360")]
    out = build_map(sets, enc, root / "maps" / "j", map_name="j", model_name="m", view_yaws_deg=(0.0, 180.0),
                    view_jitter_deg=10.0)
    rows, manifest = _table(root, "j", out.version)
    assert manifest["view_jitter_deg"] == 10.0 and manifest["schema_version"] == "3.2"
    assert rows["view_yaw_deg"] == [0.0, 180.0] * 3  # one row per view still
    rec = next(iter(iter_records(list_parts(root / "shards" / "d360"))))
    fov = FovConfig(**FOV)

    def render(yaw):
        return render_view(rec.scan_xyz, rec.K, rec.T_cam_lidar, 160, 40, fov, yaw_deg=yaw)[0]

    desc = np.asarray(rows["descriptor"], np.float32)
    for j, (centre, renders) in enumerate([(rec.depth_m, [render(10.0), render(-10.0)]),
                                           (render(180.0), [render(190.0), render(170.0)])]):
        assert all(np.count_nonzero(r) >= 0.5 * np.count_nonzero(centre) for r in renders)  # both join
        e = enc.encode_depth(np.stack([centre, *renders]).astype(np.float32))
        want = normalise((0.5 * e[0] + 0.25 * e[1] + 0.25 * e[2])[None])[0]
        np.testing.assert_allclose(desc[j], want, atol=1e-5)
        assert all(np.abs(r - centre).max() > 1.0 for r in renders)  # turned renders are other images
        assert np.abs(desc[j] - e[0]).max() > 1e-4  # ... and moved the row off the view's own descriptor
    plain = build_map(sets, enc, root / "maps" / "j", map_name="j", model_name="m", view_yaws_deg=(0.0, 180.0))
    assert plain.created and plain.version != out.version  # the jitter is part of the fingerprint
    assert _table(root, "j", plain.version)[1]["view_jitter_deg"] == 0.0


@pytest.mark.parametrize("value", [-1.0, 90.0, float("nan")])
def test_a_jitter_out_of_range_is_a_config_error(value):
    with pytest.raises(ConfigError, match="map.view_jitter_deg"):
        MapConfig(view_jitter_deg=value)


def test_a_shard_set_whose_parts_hold_another_drive_is_refused(workspace, tmp_path):  # noqa: F811
    import json
    import shutil

    from schemas.errors import InputError
    from schemas.versioning import seal

    root, enc = workspace
    copy = tmp_path / "shards" / "copy"
    shutil.copytree(root / "shards" / "d360", copy)
    m = json.loads((copy / "manifest.json").read_text())
    m["drive_id"] = "copy"
    (copy / "manifest.json").write_text(json.dumps(m) + "\n")
    with pytest.raises(InputError, match=r"copy/manifest\.json: its content does not match its content_sha256"):
        open_shard_set("copy", copy)
    (copy / "manifest.json").write_text(json.dumps(seal(m)) + "\n")  # resealed: the parts themselves are checked
    with pytest.raises(InputError, match=r"part-\S+: holds keyframes of drive 'd360', but its shard set is drive "
                                         r"'copy' \(a copied or renamed shard folder\)"):
        build_map([open_shard_set("copy", copy)], enc, tmp_path / "maps" / "c", map_name="c", model_name="m")
    assert not (tmp_path / "maps" / "c").exists() or not any((tmp_path / "maps" / "c").glob("v*"))
