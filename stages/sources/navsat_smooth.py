"""Smoothing of a NavSatFix track before distances are measured on it.

Keyframes fall every 5 m of *travelled* distance; raw GPS fixes jitter by their noise at every sample, and
at 10 Hz that jitter adds up to tens of percent of extra path length. The track is smoothed with a
Rauch-Tung-Striebel smoother over a constant-velocity model per ENU axis: each fix is weighted by the
variance its message reports (``position_covariance`` diagonal; a fallback sigma where the covariance is
unknown), and the motion model allows accelerations of about ``ACCEL_SIGMA_MPS2``.
"""
from __future__ import annotations

import numpy as np

# Standard deviation of the white acceleration noise of the motion model: a road vehicle's speed changes
# by about 1 m/s per second; larger values follow the fixes (and their noise) more closely.
ACCEL_SIGMA_MPS2 = 1.0


def fix_variances_m2(var_enu_m2: np.ndarray, default_sigma_m: float) -> np.ndarray:
    """(N, 3) per-axis variances; non-finite or non-positive entries get ``default_sigma_m ** 2``."""
    v = np.asarray(var_enu_m2, dtype=np.float64).reshape(-1, 3).copy()
    v[~(np.isfinite(v) & (v > 0))] = float(default_sigma_m) ** 2
    return v


def smooth_fix_track(stamps_ns: np.ndarray, enu_m: np.ndarray, var_enu_m2: np.ndarray,
                     default_sigma_m: float, accel_sigma_mps2: float = ACCEL_SIGMA_MPS2) -> np.ndarray:
    """RTS-smoothed (N, 3) ENU positions of fixes at strictly increasing ``stamps_ns``.

    Args:
        stamps_ns: (N,) int64 fix stamps.
        enu_m: (N, 3) fix positions, local East-North-Up metres.
        var_enu_m2: (N, 3) each fix's E, N, U variance (NaN or 0 where unknown).
        default_sigma_m: the sigma of a fix whose covariance is unknown.
        accel_sigma_mps2: the motion model's acceleration noise.
    """
    z = np.asarray(enu_m, dtype=np.float64).reshape(-1, 3)
    n = len(z)
    if n < 3:
        return z.copy()
    r = fix_variances_m2(var_enu_m2, default_sigma_m)
    dt = np.diff(np.asarray(stamps_ns, dtype=np.int64)).astype(np.float64) * 1e-9
    q = accel_sigma_mps2 ** 2
    # State per axis: position p, velocity v; covariance entries a = Ppp, b = Ppv, c = Pvv.
    xs_p, xs_v = np.empty((n, 3)), np.empty((n, 3))
    Pa, Pb, Pc = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    pred = np.empty((n, 5, 3))  # predicted p, v, a, b, c at each step (for the backward pass)
    p, v = z[0].copy(), np.zeros(3)
    a, b, c = r[0].copy(), np.zeros(3), np.full(3, 1e6)  # speed unknown at the start: a diffuse prior
    xs_p[0], xs_v[0], Pa[0], Pb[0], Pc[0] = p, v, a, b, c
    for k in range(1, n):
        h = dt[k - 1]
        p, v = p + h * v, v
        a, b, c = (a + 2 * h * b + h * h * c + q * h ** 3 / 3, b + h * c + q * h * h / 2, c + q * h)
        pred[k] = (p, v, a, b, c)
        s = a + r[k]
        kp, kv = a / s, b / s
        innov = z[k] - p
        p, v = p + kp * innov, v + kv * innov
        a, b, c = a - kp * a, b - kp * b, c - kv * b
        xs_p[k], xs_v[k], Pa[k], Pb[k], Pc[k] = p, v, a, b, c
    out = np.empty((n, 3))
    sp, sv = xs_p[-1], xs_v[-1]
    out[-1] = sp
    for k in range(n - 2, -1, -1):
        h = dt[k]
        pp, pv, pa, pb, pc = pred[k + 1]
        det = pa * pc - pb * pb
        # C = P_k F^T Ppred^-1, F = [[1, h], [0, 1]]
        m00, m01 = Pa[k] + h * Pb[k], Pb[k]
        m10, m11 = Pb[k] + h * Pc[k], Pc[k]
        i00, i01, i11 = pc / det, -pb / det, pa / det
        c00, c01 = m00 * i00 + m01 * i01, m00 * i01 + m01 * i11
        c10, c11 = m10 * i00 + m11 * i01, m10 * i01 + m11 * i11
        dp, dv = sp - pp, sv - pv
        sp, sv = xs_p[k] + c00 * dp + c01 * dv, xs_v[k] + c10 * dp + c11 * dv
        out[k] = sp
    return out
