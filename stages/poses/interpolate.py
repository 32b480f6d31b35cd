"""Rigid transforms between time samples: translation linear, rotation SLERP (scipy), ends held.

One interpolator serves every time-varying transform of the product: a trajectory's poses, a dynamic
TF edge, an IMU's orientation. Stamps are handled relative to the first sample in int64 before going
to float: epoch nanoseconds (~1.7e18) lose ~256 ns of precision in float64, relative ones do not.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def sorted_unique_stamps(stamps_ns: np.ndarray) -> np.ndarray:
    """Indices that sort ``stamps_ns`` (stable) keeping the first sample of each distinct stamp."""
    st = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    order = np.argsort(st, kind="stable")
    if order.size == 0:
        return order
    first = np.concatenate([[True], np.diff(st[order]) > 0])
    return order[first]


class PoseInterpolator:
    """``T_a_b`` at any stamp from samples ``T_a_b[i]`` at strictly increasing ``stamps_ns[i]``.

    Between two samples the translation is linear and the rotation the SLERP geodesic; before the first
    and after the last sample the end transform is held (no extrapolation). One sample: held everywhere.
    """

    def __init__(self, stamps_ns: np.ndarray, T_a_b: np.ndarray) -> None:
        """``stamps_ns`` (N,) int64 strictly increasing, ``T_a_b`` (N, 4, 4); see :func:`sorted_unique_stamps`."""
        self.stamps_ns = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        self.T_a_b = np.asarray(T_a_b, dtype=np.float64).reshape(-1, 4, 4)
        if self.stamps_ns.size == 0 or self.T_a_b.shape[0] != self.stamps_ns.size:
            raise ValueError(f"PoseInterpolator: {self.stamps_ns.size} stamps for {self.T_a_b.shape[0]} transforms")
        self._t0 = int(self.stamps_ns[0])
        self._slerp = (Slerp(self._seconds(self.stamps_ns), Rotation.from_matrix(self.T_a_b[:, :3, :3]))
                       if self.stamps_ns.size > 1 else None)

    def _seconds(self, stamps_ns: np.ndarray) -> np.ndarray:
        return (np.asarray(stamps_ns, dtype=np.int64) - self._t0).astype(np.float64) * 1e-9

    def __call__(self, query_ns: np.ndarray) -> np.ndarray:
        """(M, 4, 4) ``T_a_b`` at each query stamp."""
        s = np.asarray(query_ns, dtype=np.int64).reshape(-1)
        if self._slerp is None:
            return np.repeat(self.T_a_b[:1], s.size, axis=0)
        st = self.stamps_ns
        s = np.clip(s, st[0], st[-1])
        hi = np.clip(np.searchsorted(st, s, side="right"), 1, st.size - 1)
        lo = hi - 1
        # Weights from int64 differences: exact to the nanosecond whatever the epoch.
        w = ((s - st[lo]).astype(np.float64) / (st[hi] - st[lo]).astype(np.float64))[:, None]
        out = np.zeros((s.size, 4, 4))
        out[:, :3, 3] = (1.0 - w) * self.T_a_b[lo, :3, 3] + w * self.T_a_b[hi, :3, 3]
        out[:, :3, :3] = self._slerp(self._seconds(s)).as_matrix()
        out[:, 3, 3] = 1.0
        return out
