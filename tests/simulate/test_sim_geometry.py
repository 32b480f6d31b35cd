"""The camera and the LiDAR see the same geometry; sensor models have the specified layout."""
from __future__ import annotations

import numpy as np

from stages.simulate.camera import CameraModel
from stages.simulate.drive import T_BASE_CAM, T_BASE_LIDAR, SimulateConfig, build_world
from stages.simulate.lidar import LidarModel
from stages.simulate.preview import project_lidar


def test_intrinsics_are_kitti_like_half_resolution():
    K = CameraModel().K
    assert CameraModel().width == 621 and CameraModel().height == 188
    assert np.allclose(K, [[360.0, 0, 310.0], [0, 360.0, 93.5], [0, 0, 1]])


def test_lidar_beam_layout():
    m = LidarModel()
    d = m.ray_dirs_lidar()
    assert d.shape == (64 * 1800, 3)
    elev = np.degrees(np.arcsin(d[:, 2]))
    assert np.isclose(elev.max(), 2.0) and np.isclose(elev.min(), -24.8)
    assert len(np.unique(np.round(elev, 6))) == 64
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)


def test_lidar_points_land_on_the_surface_the_camera_sees(town0):
    """Project each scan point into the camera (both at one instant): its camera-frame depth matches the
    camera's ray-cast depth at that pixel for most points (misses are at depth edges)."""
    world = build_world(SimulateConfig(town=0, drive=0, seconds=3.0), town=town0)
    T_base = world.T_world_base(world.lidar_ns[20])[0]
    depth = world.camera.depth(T_base @ T_BASE_CAM)
    xyz, _ = world.lidar.scan(T_base @ T_BASE_LIDAR, np.random.default_rng(0), noise=False)
    T_cam_lidar = np.linalg.inv(T_BASE_CAM) @ T_BASE_LIDAR
    m = world.camera.model
    u, v, z, r = project_lidar(xyz, T_cam_lidar, m.K, m.width, m.height)
    assert len(u) > 8000  # a good part of the scan is in the camera's view
    d_cam = depth[v, u]
    err = np.abs(d_cam - z)
    tol = np.maximum(0.05, 0.02 * z)
    frac = float(np.mean(err < tol))
    assert frac > 0.90, frac
    # at the exact sub-pixel position (bilinear depth), agreement is at the mm level on smooth surfaces
    import cv2

    R, t = T_cam_lidar[:3, :3], T_cam_lidar[:3, 3]
    pc = xyz.astype(np.float64) @ R.T + t
    pc = pc[pc[:, 2] > 0.3]
    uf = m.K[0, 0] * pc[:, 0] / pc[:, 2] + m.K[0, 2]
    vf = m.K[1, 1] * pc[:, 1] / pc[:, 2] + m.K[1, 2]
    inside = (uf >= 0) & (uf <= m.width - 1) & (vf >= 0) & (vf <= m.height - 1)
    d = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    d_bil = cv2.remap(d, uf[inside].astype(np.float32)[None], vf[inside].astype(np.float32)[None],
                      cv2.INTER_LINEAR)[0]
    err_bil = np.abs(d_bil - pc[inside, 2])
    assert np.median(err_bil) < 0.01, np.median(err_bil)
    assert np.mean(err_bil < np.maximum(0.05, 0.01 * pc[inside, 2])) > 0.9
    # with noise on, the same holds within the noise (2 cm sigma)
    xyz_n, inten = world.lidar.scan(T_base @ T_BASE_LIDAR, np.random.default_rng(0))
    u, v, z, _r = project_lidar(xyz_n, T_cam_lidar, m.K, m.width, m.height)
    assert float(np.mean(np.abs(depth[v, u] - z) < np.maximum(0.1, 0.02 * z))) > 0.88
    assert 0.0 <= inten.min() and inten.max() <= 1.0 and inten.std() > 0.05


def test_points_respect_range_and_frame(town0):
    world = build_world(SimulateConfig(town=0, drive=0, seconds=1.0, azimuth_res_deg=0.5), town=town0)
    xyz, _ = world.lidar.scan(world.T_world_base(world.lidar_ns[3])[0] @ T_BASE_LIDAR, np.random.default_rng(1))
    r = np.linalg.norm(xyz, axis=1)
    assert r.min() >= 0.85 and r.max() <= 120.1
    # flat ground at z=0 is 1.73 m below the LiDAR: the lowest beams' ground hits sit there
    ground = xyz[(np.abs(xyz[:, 2] + 1.73) < 0.1)]
    assert len(ground) > 2000
    assert xyz.dtype == np.float32


def test_camera_image_varies_and_sky_is_at_top(town0):
    world = build_world(SimulateConfig(town=0, drive=0, seconds=1.0, width=160, height=48), town=town0)
    rgb, _, _ = world.render(2)
    assert rgb.shape == (48, 160, 3) and rgb.dtype == np.uint8
    assert rgb.std() > 20  # not a flat image
    _dirs, hits = world.camera.cast(world.T_world_base(world.camera_ns[2])[0] @ T_BASE_CAM)
    sky = ~hits.hit.reshape(48, 160)
    assert sky[:12].mean() > 0.05 and sky[-12:].mean() == 0.0  # sky above, ground below
    px = rgb[sky].astype(float)
    assert px[:, 2].mean() > px[:, 0].mean() + 10  # sky is bluish
    # two drives of one place differ in light and colour, not in geometry
    world1 = build_world(SimulateConfig(town=0, drive=1, seconds=1.0, width=160, height=48), town=town0)
    T = world.T_world_base(world.camera_ns[2])[0] @ T_BASE_CAM
    a = world.camera.render(T, np.random.default_rng(0)).astype(float)
    b = world1.camera.render(T, np.random.default_rng(0)).astype(float)
    assert np.abs(a - b).mean() > 8


def test_shadow_query_agrees_with_first_hit(town0):
    from stages.simulate.scene import Scene

    scene = Scene(town0.parts)
    rng = np.random.default_rng(3)
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.array([town0.x_lines[1] + 1.75, town0.y_lines[1] + 30.0, 1.7])
    hits = scene.cast(o, d)
    assert 0.5 < hits.hit.mean() < 0.95
    assert np.array_equal(scene.occluded(o, d), hits.hit)
    # distances agree with the public trimesh API's plane intersection to well under a millimetre at 10 m
    pub = scene._cast_public(o, d.astype(np.float32))
    both = hits.hit & pub.hit & (pub.dist_m < 50)
    assert np.allclose(hits.dist_m[both], pub.dist_m[both], atol=2e-3)
