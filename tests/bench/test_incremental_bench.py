"""`bench incremental` at a tiny size: the figure's comparisons hold (identical rows, kept PCA, same answers)."""
from __future__ import annotations

import pytest

from stages.bench.incremental import bench_incremental


@pytest.mark.slow
def test_incremental_bench_figures_at_a_tiny_size(tmp_path):
    r = bench_incremental(tmp_path / "w", n_existing=500, n_new=16, drive_len=250, n_queries=60)
    assert r["setup"]["existing_keyframes"] == 500 and r["setup"]["drives"] == 3
    for kind in ("flat", "compact"):
        f = r[kind]
        assert f["descriptors_identical"] is True and (f["version_incremental"], f["version_rebuild"]) == ("v0002", "v0003")
        assert f["rebuild_existing_encode_s"] > 0 and f["incremental_s"] > 0
    assert r["flat"]["top1_identical_share"] == 1.0 and r["flat"]["recall1_gap_points"] == 0.0
    assert r["compact"]["index_trained_by"] == {"incremental": "v0001", "rebuild": "v0003"}
    assert r["compact"]["recall1_gap_points"] <= 5.0
    assert not (tmp_path / "w").exists()
