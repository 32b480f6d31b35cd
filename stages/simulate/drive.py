"""Compose a simulated drive: town + route + sensors -> a time-ordered stream of ROS messages in a log.

Timeline (log time = header stamp): LiDAR scans at ``t0 + 50 ms + k / rate``, the camera a few ms
later (``camera_offset_ms``), ground-truth odometry and /tf map->base_link at ``odom_rate_hz``, an
optional noisy GPS fix at 10 Hz, /tf_static once at t0, CameraInfo with every image.
Every frame has its own seeded RNG, so frames can be rendered in any order or in worker processes
and the file is still byte-identical.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.errors import ConfigError
from stages.poses.frames import R_BASE_OPTICAL
from stages.simulate import messages as M
from stages.simulate.appearance import lighting_for_drive
from stages.simulate.camera import CameraModel, CameraRenderer
from stages.simulate.geometry import MeshParts
from stages.simulate.lidar import LidarModel, LidarScanner
from stages.index.georef import enu_to_geodetic
from stages.simulate.gnss import GnssError
from stages.simulate.route import Trajectory, drive_plan, lane_path, trajectory
from stages.simulate.scene import Scene
from stages.simulate.town import Town, build_town, parked_cars

T0_NS = 1_700_000_000_000_000_000  # 2023-11-14; drive N starts N days later
# ROS time keeps seconds in an int32: a drive must start early enough to end before 2038-01-19, so town and
# drive numbers are bounded (the last ~11 days stay free for the drive itself)
_LAST_START_S = 2**31 - 1 - 1_000_000
GPS_ORIGIN_DEG = (49.0110, 8.4160)  # lat, lon of town 0's map origin (a plausible city, KITTI's)
GPS_ORIGIN_ALT_M = 115.0  # ellipsoidal altitude of the map origin


def town_world_frame(town: int) -> str:
    """The world frame of a town's poses: each town is its own place, so a drive of one town is never taken
    for a revisit of another's map (town 0 keeps the plain 'map')."""
    return "map" if town == 0 else f"map_town{town}"


def town_gps_origin_deg(town: int) -> tuple[float, float]:
    """Lat, lon of a town's map origin: towns lie on a grid 0.05 deg (5.6 km) north and 0.08 deg (5.8 km)
    east apart, so a drive's GNSS fixes are outside every other town's map."""
    row, col = town % 400, (town // 400) % 400
    return GPS_ORIGIN_DEG[0] + 0.05 * row, GPS_ORIGIN_DEG[1] + 0.08 * col


# Mounting, KITTI-like: LiDAR 1.73 m up, camera 1.65 m up and 0.27 m ahead of it, pitched down 1 deg.
T_BASE_LIDAR = np.eye(4)
T_BASE_LIDAR[:3, 3] = [0.80, 0.0, 1.73]
T_BASE_CAM = np.eye(4)
_p = np.radians(1.0)
T_BASE_CAM[:3, :3] = np.array([[np.cos(_p), 0, np.sin(_p)], [0, 1, 0], [-np.sin(_p), 0, np.cos(_p)]]) @ R_BASE_OPTICAL
T_BASE_CAM[:3, 3] = [1.07, 0.06, 1.65]

TOPICS = {
    "image": "/camera/image_raw", "compressed": "/camera/image_raw/compressed", "info": "/camera/camera_info",
    "lidar": "/velodyne_points", "odom": "/odom", "tf": "/tf", "tf_static": "/tf_static", "gps": "/gps/fix",
}
FRAMES = {"world": "map",  # town 0's; town_world_frame(town) for the others
          "base": "base_link", "lidar": "velodyne", "camera": "camera_optical", "gps": "gps"}


@dataclass(frozen=True)
class SimulateConfig:
    """Everything that defines a simulated drive (same config -> same bytes)."""

    town: int = 0
    drive: int = 0
    seconds: float | None = None  # drive duration; None: --length-m, or one lap of the route
    length_m: float | None = None
    speed_mps: float = 10.0
    rate_hz: float = 10.0  # camera and LiDAR
    odom_rate_hz: float = 100.0
    width: int = 621
    height: int = 188
    azimuth_res_deg: float = 0.2
    max_range_m: float = 120.0
    compressed: bool = False  # jpeg CompressedImage instead of rgb8 Image
    jpeg_quality: int = 90
    compression: str = "zstd"  # MCAP chunk compression: none | lz4 | zstd (ROS 1 bags: none | lz4)
    shadows: bool = True
    gps: bool = True
    gnss_noise_m: float = 0.0  # > 0: GNSS bias RMS (m) with multipath jumps (stages/simulate/gnss.py); 0: ~1 m legacy error
    camera_offset_ms: float = 4.0

    def start_s(self) -> int:
        """The drive's first stamp in whole seconds since the epoch (town T, drive D: D days and T s past T0)."""
        return T0_NS // 1_000_000_000 + self.drive * 86_400 + self.town

    def validate(self) -> "SimulateConfig":
        """Raise ConfigError on values the simulator cannot honour."""
        checks = [
            (self.rate_hz > 0 and self.rate_hz <= 100, f"--rate {self.rate_hz}: must be in (0, 100] Hz"),
            (self.odom_rate_hz >= self.rate_hz, f"odometry rate {self.odom_rate_hz} Hz must be >= the sensor rate"),
            (self.speed_mps > 0 and self.speed_mps <= 30, f"--speed {self.speed_mps}: must be in (0, 30] m/s"),
            (16 <= self.width <= 4096 and 16 <= self.height <= 4096, f"--width/--height {self.width}x{self.height}: 16..4096"),
            (self.seconds is None or 0 < self.seconds < 1e7, f"--seconds {self.seconds}: must be in (0, 1e7) s"),
            (self.length_m is None or 0 < self.length_m < 1e8, f"--length-m {self.length_m}: must be in (0, 1e8) m"),
            (0.05 <= self.azimuth_res_deg <= 5, f"--azimuth-res {self.azimuth_res_deg}: must be in [0.05, 5] deg"),
            (self.compression in ("none", "lz4", "zstd"), f"--compression {self.compression}: none, lz4 or zstd"),
            (1 <= self.jpeg_quality <= 100, f"--jpeg-quality {self.jpeg_quality}: must be in [1, 100]"),
            (math.isfinite(self.gnss_noise_m) and self.gnss_noise_m >= 0, f"--gnss-noise-m {self.gnss_noise_m}: must be >= 0"),
            (self.town >= 0 and self.drive >= 0, "--town and --drive must be >= 0"),
            (self.start_s() <= _LAST_START_S,
             f"--town {self.town} --drive {self.drive}: the drive would start past ROS time's int32 seconds "
             f"(town + 86400 x drive must be <= {_LAST_START_S - T0_NS // 1_000_000_000:,})"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(f"simulate: {msg}")
        return self


@dataclass
class DriveWorld:
    """The built world of one drive: town, scene, sensors, trajectory and the sensor timeline."""

    config: SimulateConfig
    town: Town
    scene: Scene
    camera: CameraRenderer
    lidar: LidarScanner
    traj: Trajectory
    lidar_ns: np.ndarray  # (F,) int64 scan stamps
    camera_ns: np.ndarray  # (F,) int64 image stamps
    t0_ns: int
    lap_m: float
    duration_s: float

    def t_s(self, stamp_ns: np.ndarray) -> np.ndarray:
        """Seconds since the drive's start."""
        return (np.asarray(stamp_ns, np.int64) - self.t0_ns) * 1e-9

    def T_world_base(self, stamp_ns) -> np.ndarray:
        """(N, 4, 4) poses of base_link at ``stamp_ns``."""
        return self.traj.at(self.t_s(np.atleast_1d(stamp_ns)))

    def render(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frame ``k``: RGB (H, W, 3) uint8, LiDAR points (N, 3) float32 in the LiDAR frame, intensities."""
        c = self.config
        T_cam = self.T_world_base(self.camera_ns[k])[0] @ T_BASE_CAM
        T_lid = self.T_world_base(self.lidar_ns[k])[0] @ T_BASE_LIDAR
        rgb = self.camera.render(T_cam, np.random.default_rng([c.town, c.drive, k, 1]))
        xyz, inten = self.lidar.scan(T_lid, np.random.default_rng([c.town, c.drive, k, 2]))
        return rgb, xyz, inten


def build_world(config: SimulateConfig, town: Town | None = None) -> DriveWorld:
    """Build the town (unless given), this drive's scene, sensors, trajectory and timeline."""
    c = config.validate()
    town = town if town is not None and town.seed == c.town else build_town(c.town)
    scene = Scene(MeshParts.concatenate([town.parts, parked_cars(town, c.drive)]))
    light = lighting_for_drive(c.town, c.drive, town.n_groups)
    plan = drive_plan(town, c.drive)
    path = lane_path(town, plan)
    if c.seconds is not None:  # the duration decides: drive far enough (lapping), then cut by time
        traj = trajectory(path, plan, c.speed_mps, length_m=c.seconds * c.speed_mps * 1.6 + 50.0)
        duration = min(c.seconds, traj.duration_s)
    else:
        traj = trajectory(path, plan, c.speed_mps, length_m=c.length_m)
        duration = traj.duration_s
    t0 = c.start_s() * 1_000_000_000
    period_ns = int(round(1e9 / c.rate_hz))
    first = 50_000_000
    n = max(0, int((duration * 1e9 - first - c.camera_offset_ms * 1e6) // period_ns) + 1)
    if n == 0:
        raise ConfigError(f"simulate: a {duration:.3f} s drive holds no camera/LiDAR frame (the first comes at "
                          f"{(first + c.camera_offset_ms * 1e6) * 1e-9:.3f} s); make --seconds or --length-m larger")
    lidar_ns = t0 + first + period_ns * np.arange(n, dtype=np.int64)
    camera_ns = lidar_ns + int(round(c.camera_offset_ms * 1e6))
    cam = CameraRenderer(CameraModel(c.width, c.height), scene, light, shadows=c.shadows)
    lid = LidarScanner(LidarModel(azimuth_res_deg=c.azimuth_res_deg, max_range_m=c.max_range_m), scene)
    return DriveWorld(c, town, scene, cam, lid, traj, lidar_ns, camera_ns, t0, path.length_m, float(duration))


# --- worker processes ----------------------------------------------------------------------------------
# Workers are forked from a process that already holds the built world (town, embree BVH, sensors), so
# they start at once and share its memory copy-on-write; ray queries on a committed embree scene need no
# thread pool, so the fork is safe. Where fork is unavailable each spawned worker builds its own world.
_WORKER: DriveWorld | None = None


def _worker_init(config_dict: dict | None) -> None:
    global _WORKER
    if config_dict is not None:
        _WORKER = build_world(SimulateConfig(**config_dict))


def _worker_render(k: int):
    assert _WORKER is not None
    return _WORKER.render(k)


def iter_frames(world: DriveWorld, workers: int = 1) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Frames 0..F-1 in order, rendered here or in ``workers`` processes (same pixels either way)."""
    global _WORKER
    n = len(world.lidar_ns)
    if workers <= 1 or n < 8:
        for k in range(n):
            yield world.render(k)
        return
    if "fork" in mp.get_all_start_methods():
        ctx, init = mp.get_context("fork"), None
        _WORKER = world
    else:  # pragma: no cover - non-POSIX
        ctx, init = mp.get_context("spawn"), asdict(world.config)
    try:
        with ctx.Pool(workers, initializer=_worker_init, initargs=(init,)) as pool:
            yield from pool.imap(_worker_render, range(n), chunksize=2)
    finally:
        _WORKER = None


@dataclass
class SimulateSummary:
    """What a simulated drive contains."""

    path: Path
    frames: int
    duration_s: float
    length_m: float
    lap_m: float
    town_size_m: tuple[float, float]
    messages: dict[str, int] = field(default_factory=dict)
    bytes: int = 0
    wall_s: float = 0.0

    @property
    def frames_per_s(self) -> float:
        """Simulated frames (image + scan) per wall second."""
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0


def _events(world: DriveWorld) -> list[tuple[int, int, int]]:
    """(stamp_ns, kind, index) sorted: 0 tf_static, 1 odom + tf, 2 gps, 3 lidar, 4 camera + info."""
    c = world.config
    end_ns = world.t0_ns + int(world.duration_s * 1e9)
    odom_ns = world.t0_ns + np.arange(0, end_ns - world.t0_ns + 1, int(round(1e9 / c.odom_rate_hz)), dtype=np.int64)
    ev = [(world.t0_ns, 0, 0)]
    ev += [(int(s), 1, i) for i, s in enumerate(odom_ns)]
    if c.gps:
        gps_ns = world.t0_ns + 20_000_000 + np.arange(0, end_ns - world.t0_ns - 20_000_000, 100_000_000, dtype=np.int64)
        ev += [(int(s), 2, i) for i, s in enumerate(gps_ns)]
    ev += [(int(s), 3, k) for k, s in enumerate(world.lidar_ns)]
    ev += [(int(s), 4, k) for k, s in enumerate(world.camera_ns)]
    ev.sort()
    return ev


@dataclass
class _OdometrySamples:
    T: np.ndarray  # (N, 4, 4) T_world_base
    quat_xyzw: np.ndarray  # (N, 4) its rotations
    speed_mps: np.ndarray  # (N,)
    yaw_rate: np.ndarray  # (N,) rad/s, a 10 ms central difference


def _odometry_samples(world: DriveWorld, stamps_ns: np.ndarray) -> _OdometrySamples:
    """Poses, quaternions, speeds and yaw rates at the odometry stamps, in one batch (100 Hz: most of the
    messages of a drive; per-message scipy and interpolation calls cost more than writing them)."""
    T = world.T_world_base(stamps_ns)
    t = world.t_s(stamps_ns)
    yaw_rate = (np.interp(t + 0.005, world.traj.t_s, world.traj.yaw) - np.interp(t - 0.005, world.traj.t_s, world.traj.yaw)) / 0.01
    return _OdometrySamples(T, Rotation.from_matrix(T[:, :3, :3]).as_quat(), world.traj.speed_at(t), yaw_rate)


def write_drive(world: DriveWorld, sink, workers: int = 1,
                on_frame: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None] | None = None,
                progress: Callable[..., None] | None = None) -> dict[str, int]:
    """Write every message of ``world`` into ``sink`` in log-time order; returns counts per topic."""
    c = world.config
    b = sink.builder
    counts: dict[str, int] = {}
    K = world.camera.model.K
    frames = iter_frames(world, workers)
    current: dict[int, tuple] = {}
    gnss = GnssError(c.gnss_noise_m, np.random.default_rng([c.town, c.drive, 9]))

    def put(topic: str, msgtype: str, stamp: int, msg) -> None:
        sink.write(topic, msgtype, stamp, msg)
        counts[topic] = counts.get(topic, 0) + 1

    next_k = [0]

    def frame(k: int):
        while k not in current:  # frames arrive in order; a frame is held from its scan to its image
            j = next_k[0]
            next_k[0] += 1
            current[j] = next(frames)
            if on_frame is not None:
                on_frame(j, *current[j])
        return current[k]

    events = _events(world)
    odom_ns = np.zeros(sum(1 for _, kind, _ in events if kind == 1), np.int64)
    for stamp, kind, i in events:
        if kind == 1:
            odom_ns[i] = stamp
    odom = _odometry_samples(world, odom_ns)
    for stamp, kind, i in events:
        if kind == 0:
            put(TOPICS["tf_static"], M.TF, stamp, b.tf([
                b.transform(stamp, FRAMES["base"], FRAMES["lidar"], T_BASE_LIDAR),
                b.transform(stamp, FRAMES["base"], FRAMES["camera"], T_BASE_CAM)]))
        elif kind == 1:
            T, q, v, yaw_rate = odom.T[i], odom.quat_xyzw[i], float(odom.speed_mps[i]), float(odom.yaw_rate[i])
            put(TOPICS["odom"], M.ODOMETRY, stamp,
                b.odometry(stamp, T, np.array([v, 0.0, 0.0]), np.array([0.0, 0.0, yaw_rate]), town_world_frame(c.town), FRAMES["base"],
                           quat_xyzw=q))
            put(TOPICS["tf"], M.TF, stamp, b.tf([b.transform(stamp, town_world_frame(c.town), FRAMES["base"], T, quat_xyzw=q)]))
        elif kind == 2:
            T = world.T_world_base(stamp)[0]
            err, sigma_m = gnss.step(world.t_s(stamp))
            # the map frame's x is East, y North, about the town's origin (exact WGS84, not a sphere)
            lat, lon, alt = enu_to_geodetic(T[:3, 3] + err, (*town_gps_origin_deg(c.town), GPS_ORIGIN_ALT_M))
            put(TOPICS["gps"], M.NAVSATFIX, stamp, b.navsat(stamp, float(lat[0]), float(lon[0]), float(alt[0]), sigma_m, FRAMES["gps"]))
        elif kind == 3:
            _rgb, xyz, inten = frame(i)
            put(TOPICS["lidar"], M.POINTCLOUD2, stamp, b.cloud(stamp, xyz, inten, FRAMES["lidar"]))
        else:
            rgb, _xyz, _inten = frame(i)
            current.pop(i)
            if c.compressed:
                put(TOPICS["compressed"], M.COMPRESSED, stamp, b.compressed(stamp, rgb, FRAMES["camera"], c.jpeg_quality))
            else:
                put(TOPICS["image"], M.IMAGE, stamp, b.image(stamp, rgb, FRAMES["camera"]))
            put(TOPICS["info"], M.CAMERA_INFO, stamp, b.camera_info(stamp, K, c.width, c.height, FRAMES["camera"]))
            if progress is not None:
                progress(1)
    frames.close()
    return counts


def simulate_drive(config: SimulateConfig, out_path: Path, workers: int = 1, town: Town | None = None,
                   on_frame: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None] | None = None,
                   progress: Callable[..., None] | None = None) -> SimulateSummary:
    """Simulate ``config``'s drive into ``out_path`` (.mcap or .bag), atomically; returns a summary."""
    from stages.simulate.writer import open_sink

    t_start = time.perf_counter()
    world = build_world(config, town)
    with open_sink(Path(out_path), compression=config.compression) as sink:
        counts = write_drive(world, sink, workers=workers, on_frame=on_frame, progress=progress)
    wall = time.perf_counter() - t_start
    n = len(world.lidar_ns)
    s_end = float(np.interp(world.duration_s, world.traj.t_s, world.traj.s_m))
    return SimulateSummary(path=Path(out_path), frames=n, duration_s=float(world.duration_s),
                           length_m=s_end, lap_m=world.lap_m, town_size_m=world.town.size_m, messages=counts,
                           bytes=Path(out_path).stat().st_size, wall_s=wall)


class PreviewCollector:
    """An ``on_frame`` callback that keeps a few evenly spaced frames for a contact sheet."""

    def __init__(self, world: DriveWorld, n_frames: int = 6):
        n = len(world.lidar_ns)
        self.world = world
        self.indices = set(np.unique(np.linspace(0, max(n - 1, 0), min(n_frames, n)).round().astype(int)).tolist())
        self.tiles: list[tuple[np.ndarray, np.ndarray, str]] = []

    def T_cam_lidar(self, k: int) -> np.ndarray:
        """LiDAR frame at the scan's stamp -> camera frame at the image's stamp (includes the motion between)."""
        w = self.world
        T_wc = w.T_world_base(w.camera_ns[k])[0] @ T_BASE_CAM
        T_wl = w.T_world_base(w.lidar_ns[k])[0] @ T_BASE_LIDAR
        return np.linalg.inv(T_wc) @ T_wl

    def __call__(self, k: int, rgb: np.ndarray, xyz: np.ndarray, _intensity: np.ndarray) -> None:
        if k not in self.indices:
            return
        from stages.simulate.preview import overlay, project_lidar

        w = self.world
        m = w.camera.model
        u, v, _z, r = project_lidar(xyz, self.T_cam_lidar(k), m.K, m.width, m.height)
        t = float(w.t_s(w.camera_ns[k]))
        s = float(np.interp(t, w.traj.t_s, w.traj.s_m))
        cap = (f"town {w.config.town} drive {w.config.drive}  frame {k}  t={t:.1f} s  travelled {s:.0f} m  "
               f"{len(xyz)} points, {len(u)} in view")
        self.tiles.append((rgb, overlay(rgb, u, v, r), cap))

    def png(self) -> bytes:
        """The contact sheet as PNG bytes."""
        from stages.simulate.preview import contact_sheet, encode_png

        if not self.tiles:
            raise ConfigError("simulate --preview: the drive has no frames to show; make it longer")
        return encode_png(contact_sheet(self.tiles))
