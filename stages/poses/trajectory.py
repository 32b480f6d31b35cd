"""One trajectory of a body in a world frame, interpolated at sensor stamps (linear translation + SLERP)."""
from __future__ import annotations

import numpy as np

from schemas.errors import InputError
from stages.poses.interpolate import PoseInterpolator, sorted_unique_stamps


class Trajectory:
    """Poses ``T_world_body[i]`` (maps body points into the world) at ``stamps_ns[i]``, interpolable in time.

    Exact duplicate stamps are dropped (the first sample is kept); stamps going backwards, non-finite
    poses or fewer than two samples raise :class:`InputError`.

    ``covers`` accepts stamps up to half the median sample period outside ``[first, last]``: a sensor
    stamp that close to the end of the pose stream is still within the pose source's own time
    resolution, and ``interpolate`` holds the end pose there instead of extrapolating.
    """

    def __init__(self, stamps_ns: np.ndarray, T_world_body: np.ndarray, source: str = "poses"):
        """Validate and index the samples; ``source`` names them in error messages (topic or file)."""
        stamps = np.asarray(stamps_ns)
        poses = np.asarray(T_world_body, dtype=np.float64)
        self.source = source
        if stamps.ndim != 1 or poses.shape != (stamps.shape[0], 4, 4):
            raise InputError(
                f"{source}: expected stamps (N,) and poses (N, 4, 4), got {stamps.shape} and {poses.shape}"
            )
        if not np.issubdtype(stamps.dtype, np.integer):
            raise InputError(f"{source}: pose stamps must be integer nanoseconds, got dtype {stamps.dtype}")
        stamps = stamps.astype(np.int64)
        if not np.all(np.isfinite(poses)):
            bad = int(np.flatnonzero(~np.isfinite(poses).reshape(len(poses), -1).all(axis=1))[0])
            raise InputError(
                f"{source}: pose {bad} (stamp {int(stamps[bad])} ns) is not finite; fix or drop it in the log"
            )
        steps = np.diff(stamps)
        if np.any(steps < 0):
            bad = int(np.flatnonzero(steps < 0)[0]) + 1
            raise InputError(
                f"{source}: pose stamps go backwards at sample {bad} "
                f"({int(stamps[bad - 1])} ns -> {int(stamps[bad])} ns); sort the poses by time"
            )
        keep = sorted_unique_stamps(stamps)  # robust to duplicates the reader missed
        stamps, poses = stamps[keep], poses[keep]
        if len(stamps) < 2:
            raise InputError(
                f"{source}: {len(stamps)} distinct pose sample(s); a trajectory needs at least 2 "
                "(record the pose/odometry topic for the whole drive)"
            )
        self.stamps_ns = stamps
        self.T_world_body = poses
        self.period_ns = float(np.median(np.diff(stamps)))
        self.tolerance_ns = 0.5 * self.period_ns
        self._interpolate = PoseInterpolator(stamps, poses)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def covers(self, stamps_ns: np.ndarray) -> np.ndarray:
        """Bool mask: which stamps lie in ``[first, last]`` widened by half the median sample period."""
        s = np.asarray(stamps_ns, dtype=np.int64)
        return (s >= self.stamps_ns[0] - self.tolerance_ns) & (s <= self.stamps_ns[-1] + self.tolerance_ns)

    def interpolate(self, stamps_ns: np.ndarray) -> np.ndarray:
        """``T_world_body`` at each stamp, (M, 4, 4): translation linear, rotation SLERP between neighbours."""
        s = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        inside = self.covers(s)
        if not np.all(inside):
            bad = int(s[~inside][0])
            raise InputError(
                f"{self.source}: stamp {bad} ns is outside the pose stream "
                f"[{int(self.stamps_ns[0])}, {int(self.stamps_ns[-1])}] ns; skip frames where covers() is False"
            )
        # Within the tolerance past either end the end pose is held (no extrapolation).
        return self._interpolate(s)


def travelled_m(T_world: np.ndarray) -> np.ndarray:
    """Cumulative path length (m) of the translations of ``T_world`` (N, 4, 4); element 0 is 0."""
    T = np.asarray(T_world, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"travelled_m: expected poses (N, 4, 4), got {T.shape}")
    if len(T) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])
