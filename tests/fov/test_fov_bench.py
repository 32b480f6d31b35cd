"""The FoV timing function returns figures (numbers checked, timings only for sanity)."""
from stages.bench.completion import synthetic_scan, time_completion


def test_time_completion_figures():
    f = time_completion(width=200, height=32, repeats=2, density=0.2)
    assert f["completion_size"] == "200x32" and f["projection_points"] == 120_000 == len(synthetic_scan())
    assert abs(f["completion_density"] - 0.2) < 0.02
    assert f["completion_valid_after"] > f["completion_density"]
    for key in ("completion_ms_median", "projection_ms_median", "fov_transform_ms_median"):
        assert 0 < f[key] < 5_000
