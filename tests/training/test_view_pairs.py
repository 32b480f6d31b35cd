"""Training positives from virtual views: which (keyframe, view) pairs are positives, and their depth images."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import build_config
from schemas.config import FovConfig
from schemas.errors import ConfigError
from stages.encoder.preprocess import resize_depth_min
from stages.fov.transform import render_view
from stages.shards.reader import iter_records, list_parts
from stages.training.dataset import KeyframeStore
from stages.training.view_pairs import training_yaws, view_axes, view_positive_codes
from tests.fov.view_scene import camera_T_cam_lidar


def _pose(x: float, heading_deg: float) -> np.ndarray:
    """T_world_cam of a level camera at (x, 0, 1.5) heading ``heading_deg`` from world +x (LiDAR axes = world's)."""
    a = np.radians(heading_deg)
    T_world_lidar = np.eye(4)
    T_world_lidar[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T_world_lidar[:3, 3] = [x, 0.0, 1.5]
    return T_world_lidar @ np.linalg.inv(camera_T_cam_lidar())


def test_training_yaws_put_the_real_view_first():
    assert training_yaws((0.0, 180.0)) == (0.0, 180.0)
    assert training_yaws((180.0, 90.0)) == (0.0, 180.0, 90.0)
    assert training_yaws((-180.0, 180.0, 360.0 - 1e-9)) == (0.0, -180.0, 360.0 - 1e-9)


def test_an_opposite_drive_is_a_positive_of_the_turned_view_only():
    # Drive A heads +x at x = 0, 5, 10; drive B heads -x at x = 0.5, 5.5, 10.5; one crossing keyframe heads +y.
    T = [_pose(x, 0.0) for x in (0, 5, 10)] + [_pose(x + 0.5, 180.0) for x in (0, 5, 10)] + [_pose(5.0, 90.0)]
    T_cam_lidar = [camera_T_cam_lidar()] * len(T)
    pos = np.array([t[:3, 3] for t in T])
    yaws = (0.0, 180.0)
    axes = view_axes(np.array(T), np.array(T_cam_lidar), yaws)
    np.testing.assert_allclose(axes[0], [[1, 0, 0], [-1, 0, 0]], atol=1e-12)
    codes = view_positive_codes(pos, axes, radius_m=3.0, max_angle_deg=35.0)
    # Keyframe A1 (x = 5): itself (real view) and B1 turned by 180 deg; not B1's real view, not the crossing one.
    assert codes[1].tolist() == [1 * 2 + 0, 4 * 2 + 1]
    assert codes[4].tolist() == [1 * 2 + 1, 4 * 2 + 0]
    assert codes[6].tolist() == [6 * 2 + 0]
    # With four views the crossing keyframe's 270 deg view (turned right: heading +x) is a positive of A1 too.
    yaws4 = (0.0, 90.0, 180.0, 270.0)
    codes4 = view_positive_codes(pos, view_axes(np.array(T), np.array(T_cam_lidar), yaws4), 3.0, 35.0)
    assert codes4[1].tolist() == [1 * 4 + 0, 4 * 4 + 2, 6 * 4 + 3]


def test_a_drive_a_lane_over_pairs_with_turned_views_within_their_own_radius():
    # Drive A heads +x along y = 0; drive B heads -x a lane over (y = 3.5 m), 1 m behind: 3.64 m apart.
    T_a = _pose(0.0, 0.0)
    T_b = _pose(1.0, 180.0)
    T_b[1, 3] = 3.5
    T_far = _pose(4.5, 180.0)  # also a lane over, but 5.6 m away
    T_far[1, 3] = 3.5
    T = np.array([T_a, T_b, T_far])
    pos = T[:, :3, 3]
    axes = view_axes(T, np.array([camera_T_cam_lidar()] * 3), (0.0, 180.0))
    # one radius for both (the real views' 3 m): the lane-over keyframe is too far to pair with
    assert view_positive_codes(pos, axes, 3.0, 35.0)[0].tolist() == [0]
    # turned views within 5 m: B's 180 deg view pairs with A (and A's with B); the far one and B's real view do not
    codes = view_positive_codes(pos, axes, 3.0, 35.0, view_radius_m=5.0)
    assert codes[0].tolist() == [0 * 2 + 0, 1 * 2 + 1]
    assert codes[1].tolist() == [0 * 2 + 1, 1 * 2 + 0]
    # the real views keep their own (smaller) radius: a same-direction keyframe 4 m ahead is no positive
    T_ahead = _pose(4.0, 0.0)
    T2 = np.array([T_a, T_ahead])
    codes2 = view_positive_codes(T2[:, :3, 3], view_axes(T2, np.array([camera_T_cam_lidar()] * 2), (0.0, 180.0)),
                                 3.0, 35.0, view_radius_m=5.0)
    assert codes2[0].tolist() == [0]


def test_store_renders_the_views_from_the_stored_scan(tmp_path):
    from tests.index.test_map_views import FOV, _write_drive

    folder = _write_drive(tmp_path, "d", count=2)
    cfg = build_config("tiny", overrides=["model.input_width=80", "model.input_height=20"]).model
    store = KeyframeStore(list_parts(folder), cfg, view_yaws_deg=(0.0, 180.0), fov=FovConfig(**FOV))
    rec = next(iter(iter_records(list_parts(folder))))
    kf = store.get(0)
    back, _, _ = render_view(rec.scan_xyz, rec.K, rec.T_cam_lidar, 160, 40, FovConfig(**FOV), yaw_deg=180.0)
    assert len(kf.view_depth_m) == 1
    np.testing.assert_array_equal(kf.view_depth_m[0], resize_depth_min(back, 80, 20))
    assert not np.array_equal(kf.view_depth_m[0], kf.depth_m)
    np.testing.assert_allclose(store.T_cam_lidar[0], camera_T_cam_lidar())
    # The frustum cloud for augmentation comes from the same scan: every point lands in the real image.
    assert 0 < len(kf.cloud_xyz) < len(rec.scan_xyz)


def test_store_without_cloud_skips_the_scan_and_keeps_the_pixels(tmp_path):
    from tests.index.test_map_views import FOV, _write_drive

    folder = _write_drive(tmp_path, "d", count=3)
    cfg = build_config("tiny", overrides=["model.input_width=80", "model.input_height=20"]).model
    full = KeyframeStore(list_parts(folder), cfg, fov=FovConfig(**FOV))
    lean = KeyframeStore(list_parts(folder), cfg, fov=FovConfig(**FOV), need_cloud=False)
    for i in range(3):
        a, b = full.get(i), lean.get(i)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
        np.testing.assert_array_equal(a.K, b.K)
        assert len(a.cloud_xyz) > 100 and b.cloud_xyz.shape == (0, 3)
    # Virtual views still need the scan: asked for, they are rendered whatever need_cloud says.
    views = KeyframeStore(list_parts(folder), cfg, view_yaws_deg=(0.0, 180.0), fov=FovConfig(**FOV), need_cloud=False)
    assert len(views.get(0).view_depth_m) == 1 and views.get(0).view_depth_m[0].max() > 0


def test_trainer_decodes_scans_only_for_depth_augmentation(tmp_path):
    from stages.training.loop import Trainer
    from tests.index.test_map_views import _write_drive

    folder = _write_drive(tmp_path, "d", count=4)
    off = Trainer(list_parts(folder), build_config("tiny", overrides=["train.augment_prob=0.0"]), tmp_path / "a.pt")
    on = Trainer(list_parts(folder), build_config("tiny", overrides=["train.augment_prob=0.5"]), tmp_path / "b.pt")
    assert off.store.need_cloud is False and on.store.need_cloud is True


def test_view_positives_need_infonce_and_an_angle_limit(tmp_path):
    from stages.training.loop import Trainer
    from tests.index.test_map_views import _write_drive

    folder = _write_drive(tmp_path, "d", count=4)
    cfg = build_config("paper", overrides=["train.view_positives=true"])
    with pytest.raises(ConfigError, match=r"train.view_positives needs train.loss = 'infonce' and train.positive_max_angle_deg > 0"):
        Trainer(list_parts(folder), cfg, tmp_path / "m.pt")


def test_a_training_step_pairs_cameras_with_the_other_drive_turned_views(tmp_path):
    from stages.training.loop import Trainer
    from tests.index.test_map_views import _write_drive

    parts = list_parts(_write_drive(tmp_path, "a", count=8)) + list_parts(_write_drive(tmp_path, "b", count=8, heading_deg=180.0))
    over = ["model.input_width=80", "model.input_height=20", "train.val_fraction=0", "train.batch_size=16",
            "train.negative_radius_m=4", "train.view_positives=true", "train.view_positive_radius_m=4",
            "fov.out_width=160", "fov.out_height=40"]
    trainer = Trainer(parts, build_config("tiny", overrides=over), tmp_path / "m.pt")
    assert trainer.store.view_yaws_deg == (0.0, 180.0)
    # Keyframe a3 (x = 15 m, heading +x): itself and b3 (same place, heading -x) turned by 180 deg.
    b3 = int(np.flatnonzero((trainer.store.drive_ids == "b") & (trainer.store.keyframe_index == 3))[0])
    a3 = int(np.flatnonzero((trainer.store.drive_ids == "a") & (trainer.store.keyframe_index == 3))[0])
    assert sorted(trainer.view_codes[a3].tolist()) == [a3 * 2 + 0, b3 * 2 + 1]
    used = []
    real = trainer._depth_batch

    def spy(ids, rng=None, flip=None, views=None):
        used.append(np.asarray(views))
        return real(ids, rng, flip=flip, views=views)

    trainer._depth_batch = spy
    loss = trainer.train_step_infonce(np.arange(16), np.random.default_rng(0))
    assert np.isfinite(loss) and len(used) == 1 and 0 < (used[0] == 1).sum() < 16
