"""Trajectory interpolation (linear + SLERP), coverage, validation and travelled distance."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from schemas.errors import InputError
from stages.poses.trajectory import Trajectory, travelled_m


def _pose(rotvec_deg=(0, 0, 0), xyz=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(rotvec_deg)).as_matrix()
    T[:3, 3] = xyz
    return T


def test_slerp_midpoint_and_linear_translation():
    traj = Trajectory(np.array([0, 1_000_000_000]), np.stack([_pose((0, 0, 0), (0, 0, 0)), _pose((0, 0, 90), (10, -4, 2))]))
    T = traj.interpolate(np.array([500_000_000, 250_000_000]))
    assert T.shape == (2, 4, 4)
    # Midpoint of 0 deg and 90 deg about z: exactly 45 deg about z.
    np.testing.assert_allclose(Rotation.from_matrix(T[0, :3, :3]).as_rotvec(), np.deg2rad([0, 0, 45]), atol=1e-12)
    np.testing.assert_allclose(Rotation.from_matrix(T[1, :3, :3]).as_rotvec(), np.deg2rad([0, 0, 22.5]), atol=1e-12)
    np.testing.assert_allclose(T[0, :3, 3], [5, -2, 1], atol=1e-12)
    np.testing.assert_allclose(T[1, :3, 3], [2.5, -1, 0.5], atol=1e-12)
    np.testing.assert_array_equal(T[:, 3], [[0, 0, 0, 1]] * 2)


def test_slerp_between_general_rotations_is_the_geodesic_midpoint():
    R0 = Rotation.from_euler("xyz", [30, 0, 0], degrees=True)
    R1 = R0 * Rotation.from_euler("z", 60, degrees=True)  # 60 deg apart about the body z axis
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[0, :3, :3], poses[1, :3, :3] = R0.as_matrix(), R1.as_matrix()
    mid = Trajectory(np.array([10, 20]), poses).interpolate(np.array([15]))[0]
    rel = R0.inv() * Rotation.from_matrix(mid[:3, :3])
    np.testing.assert_allclose(rel.as_rotvec(), np.deg2rad([0, 0, 30]), atol=1e-12)


def test_epoch_stamps_keep_nanosecond_precision():
    t0 = 1_700_000_000_123_456_789
    traj = Trajectory(np.array([t0, t0 + 100_000_000]), np.stack([_pose(xyz=(0, 0, 0)), _pose(xyz=(100, 0, 0))]))
    # 1 ns after t0 at 1000 m/s: 1 micrometre.
    assert traj.interpolate(np.array([t0 + 1]))[0, 0, 3] == pytest.approx(1e-6, abs=1e-9)


def test_covers_half_a_period_and_holds_end_pose():
    stamps = np.arange(0, 1001, 100, dtype=np.int64)
    poses = np.stack([_pose(xyz=(s / 100.0, 0, 0)) for s in stamps])
    traj = Trajectory(stamps, poses)
    assert traj.tolerance_ns == 50.0
    np.testing.assert_array_equal(traj.covers(np.array([-51, -50, 0, 1000, 1050, 1051])), [False, True, True, True, True, False])
    T = traj.interpolate(np.array([-50, 1040, 350]))
    np.testing.assert_allclose(T[:, 0, 3], [0.0, 10.0, 3.5])
    with pytest.raises(InputError, match=r"odom: stamp 1051 ns is outside the pose stream \[0, 1000\] ns; skip frames"):
        Trajectory(stamps, poses, source="odom").interpolate(np.array([500, 1051]))


def test_duplicates_dropped_first_kept():
    traj = Trajectory(np.array([0, 10, 10, 20]), np.stack([_pose(xyz=(0, 0, 0)), _pose(xyz=(1, 0, 0)), _pose(xyz=(9, 0, 0)), _pose(xyz=(2, 0, 0))]))
    assert len(traj) == 3
    np.testing.assert_allclose(traj.interpolate(np.array([10, 15]))[:, 0, 3], [1.0, 1.5])


def test_validation_messages():
    with pytest.raises(InputError, match=r"/odom: 1 distinct pose sample\(s\); a trajectory needs at least 2"):
        Trajectory(np.array([5, 5]), np.stack([np.eye(4), np.eye(4)]), source="/odom")
    bad = np.stack([np.eye(4)] * 3)
    bad[1, 0, 3] = np.nan
    with pytest.raises(InputError, match=r"/odom: pose 1 \(stamp 10 ns\) is not finite"):
        Trajectory(np.array([0, 10, 20]), bad, source="/odom")
    with pytest.raises(InputError, match=r"pose stamps go backwards at sample 2 \(20 ns -> 15 ns\); sort the poses"):
        Trajectory(np.array([0, 20, 15]), np.stack([np.eye(4)] * 3))
    with pytest.raises(InputError, match=r"expected stamps \(N,\) and poses \(N, 4, 4\)"):
        Trajectory(np.array([0, 1]), np.eye(4))
    with pytest.raises(InputError, match="pose stamps must be integer nanoseconds"):
        Trajectory(np.array([0.0, 1.0]), np.stack([np.eye(4)] * 2))


def test_travelled_on_a_square_path():
    corners = [(0, 0, 0), (2, 0, 0), (2, 2, 0), (0, 2, 0), (0, 0, 0), (0, 0, 3)]
    d = travelled_m(np.stack([_pose(xyz=c) for c in corners]))
    np.testing.assert_allclose(d, [0, 2, 4, 6, 8, 11])
    assert d.dtype == np.float64
    assert travelled_m(np.zeros((0, 4, 4))).shape == (0,)
