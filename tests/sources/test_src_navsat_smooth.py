"""NavSatFix tracks are smoothed by their covariance before distances: keyframes as from Odometry."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.config import build_config
from stages.ingest.run import plan_keyframes
from stages.sources.open import open_log


def _length_m(enu: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(enu[:, :2], axis=0), axis=1).sum())


def test_smoothing_removes_the_noise_length_and_weights_by_covariance():
    from stages.sources.navsat_smooth import smooth_fix_track

    rng = np.random.default_rng(5)
    stamps = np.arange(600, dtype=np.int64) * 100_000_000  # 10 Hz, 60 s
    t = stamps * 1e-9
    truth = np.stack([10.0 * t, 20.0 * np.sin(t / 8.0), np.zeros_like(t)], axis=1)
    noisy = truth + rng.normal(0.0, 0.5, truth.shape)
    var = np.full(truth.shape, 1.5 ** 2)
    assert _length_m(noisy) > 1.2 * _length_m(truth)  # raw fixes: > 20 % too long
    smooth = smooth_fix_track(stamps, noisy, var, default_sigma_m=3.0)
    assert abs(_length_m(smooth) / _length_m(truth) - 1.0) < 0.01
    # One fix 30 m off: reported as precise (0.1 m) it pulls the track, reported as poor (100 m) it barely does.
    bad = noisy.copy()
    bad[300, 1] += 30.0
    var_precise, var_poor = var.copy(), var.copy()
    var_precise[300], var_poor[300] = 0.1 ** 2, 100.0 ** 2
    assert abs(smooth_fix_track(stamps, bad, var_precise, 3.0)[300, 1] - truth[300, 1]) > 20.0
    assert abs(smooth_fix_track(stamps, bad, var_poor, 3.0)[300, 1] - truth[300, 1]) < 0.5
    # An exactly linear track (no covariance given) is kept as it is.
    line = np.stack([1.112 * np.arange(6), np.zeros(6), np.zeros(6)], axis=1)
    out = smooth_fix_track(stamps[:6], line, np.full((6, 3), np.nan), 3.0)
    np.testing.assert_allclose(out, line, atol=1e-3)


@pytest.mark.slow
def test_navsatfix_keyframes_within_10_percent_of_odometry(run_cli, tmp_path):
    log = tmp_path / "gps.mcap"
    code, _, err = run_cli("simulate", "--out", log, "--length-m", "150", "--width", "32", "--height", "16",
                           "--azimuth-res", "4", "--no-shadows")
    assert code == 0, err
    counts, lengths = {}, {}
    for topic in ("/odom", "/gps/fix"):
        cfg = build_config("tiny", None, [])
        cfg = replace(cfg, source=replace(cfg.source, pose_topic=topic))
        log_r = open_log(log)
        plan = plan_keyframes(log_r.index(cfg.source, need_lidar=True), cfg)
        log_r.close()
        counts[topic], lengths[topic] = len(plan.cam_idx), plan.drive_length_m
    assert counts["/odom"] >= 28  # 150 m at 5 m
    assert abs(counts["/gps/fix"] - counts["/odom"]) <= 0.1 * counts["/odom"]
    assert abs(lengths["/gps/fix"] / lengths["/odom"] - 1.0) < 0.05
