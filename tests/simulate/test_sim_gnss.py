"""The simulator's GNSS error model: a slow bias of the asked size, multipath jumps, honest covariance."""
from __future__ import annotations

import numpy as np

from stages.simulate.gnss import GnssError


def _run(noise_m: float, seconds: float = 3600.0, seed: int = 0):
    g = GnssError(noise_m, np.random.default_rng(seed))
    t = np.arange(0.0, seconds, 0.1)
    out = [g.step(float(s)) for s in t]
    return t, np.array([e for e, _ in out]), np.array([s for _, s in out])


def test_bias_size_jumps_and_reported_sigma():
    t, err, sigma = _run(5.0)
    horiz = np.linalg.norm(err[:, :2], axis=1)
    calm = sigma == sigma.min()
    rms = float(np.sqrt(np.mean(horiz[calm] ** 2)))
    assert 3.5 < rms < 7.0  # one hour: the Gauss-Markov bias (tau 60 s) averages near its 5 m RMS
    # the bias is slow: errors 1 s apart differ far less than the bias itself
    step = np.linalg.norm(np.diff(err[calm][:, :2], axis=0), axis=1)
    assert np.median(step) < 1.5
    # multipath: about one jump a minute, 2-8 s long, reported with an inflated sigma
    starts = np.flatnonzero(np.diff((~calm).astype(int)) == 1)
    assert 30 <= len(starts) <= 100
    assert 0.03 < (~calm).mean() < 0.15
    assert np.median(horiz[~calm]) > 2 * np.median(horiz[calm])
    assert np.allclose(sigma[calm], sigma[calm][0]) and 3.0 < sigma[calm][0] < 4.5  # per-axis 1-sigma of 5 m RMS
    assert np.allclose(sigma[~calm], 3 * sigma[calm][0])


def test_zero_noise_keeps_the_legacy_metre_level_error():
    _t, err, sigma = _run(0.0, seconds=600.0)
    assert np.all(sigma == 1.5) and np.all(err[:, 2] == 0)
    assert np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1))) < 2.5
