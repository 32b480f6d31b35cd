"""Ingest bench: writes one drive (10 Hz, 1242x375 rgb8, ~120k-point clouds, 10 m/s so one frame in five
is a 5 m keyframe) as an uncompressed MCAP of about ``size_gb`` and as a zstd MCAP (images and clouds in
chunks of their own, the simulator's layout), then measures in one run, per file: bytes the ingest read
(the reader's own count), ingest wall (after the process's one-off imports) and keyframes/s, ``cat FILE > /dev/null`` wall beside it, peak RSS
of the ingest process; and the zstd file once more with every frame a keyframe (1 m spacing). Other logs
(e.g. a kitti2mcap recording) can be measured beside them. The page cache is left as it is unless
``drop_caches`` (machine-wide, root only). Returns figures; prints nothing.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from stages.bench.completion import K_KITTI, KITTI_H, KITTI_W, synthetic_scan, time_completion
from stages.poses.frames import R_BASE_OPTICAL


def write_bench_mcap(path: Path, size_gb: float, speed_mps: float = 10.0, rate_hz: float = 10.0,
                     n_points: int = 120_000, compression: str = "none") -> dict:
    """Write the bench drive; returns {frames, size_bytes, write_s}."""
    from stages.simulate.writer import McapSink
    from stages.io.atomic import atomic_path

    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    scan = synthetic_scan(n_azimuth=max(1, n_points // 64))[:n_points]
    intensity = rng.random(len(scan)).astype(np.float32)
    per_frame = KITTI_W * KITTI_H * 3 + len(scan) * 16 + 2000
    n_frames = int(np.ceil(size_gb * 1e9 / per_frame))
    base = rng.integers(0, 256, (KITTI_H, KITTI_W, 3), dtype=np.uint8)
    T_base_cam = np.eye(4)
    T_base_cam[:3, :3] = R_BASE_OPTICAL
    T_base_cam[:3, 3] = [0.3, 0.0, 1.6]
    T_base_lidar = np.eye(4)
    T_base_lidar[:3, 3] = [0.0, 0.0, 1.7]
    t_start = 1_700_000_000_000_000_000
    dt = int(1e9 / rate_hz)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        sink = McapSink(fh, compression=compression, chunk_size=4 << 20)
        b = sink.builder
        sink.write("/tf_static", "tf2_msgs/msg/TFMessage", t_start, b.tf([
            b.transform(t_start, "base_link", "camera", T_base_cam),
            b.transform(t_start, "base_link", "velodyne", T_base_lidar)]))
        sink.write("/camera/camera_info", "sensor_msgs/msg/CameraInfo", t_start,
                   b.camera_info(t_start, K_KITTI, KITTI_W, KITTI_H, "camera"))
        odo_per_frame = 5  # 50 Hz odometry
        for k in range(n_frames):
            s = t_start + k * dt
            for j in range(odo_per_frame):
                so = s + j * dt // odo_per_frame
                T = np.eye(4)
                T[0, 3] = speed_mps * (so - t_start) * 1e-9
                sink.write("/odom", "nav_msgs/msg/Odometry", so,
                           b.odometry(so, T, np.array([speed_mps, 0, 0]), np.zeros(3), "map", "base_link"))
            img = np.roll(base, k * 7, axis=1)
            sink.write("/camera/image_raw", "sensor_msgs/msg/Image", s + 3_000_000, b.image(s + 3_000_000, img, "camera"))
            sink.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", s, b.cloud(s, scan, intensity, "velodyne"))
        sink.finish()
    return {"frames": n_frames, "size_bytes": path.stat().st_size, "write_s": time.perf_counter() - t0}


_CHILD = r"""
import json, resource, sys, time
from pathlib import Path
import cv2, pyarrow.parquet, scipy.spatial.transform  # one-off imports ingest does lazily: not timed
from rosbags.typesys import Stores, get_typestore
get_typestore(Stores.ROS2_HUMBLE)  # the MCAP reader's base typestore (imports every ROS 2 store module)
try:
    import pandas  # noqa: F401 - pyarrow imports it when it builds its first table, if installed
except ImportError:
    pass
from dataclasses import replace
from schemas.config import KeyframeConfig, ModalinkConfig
from stages.ingest.run import ingest_log
log, out, spacing = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
cfg = replace(ModalinkConfig(), keyframes=KeyframeConfig(spacing_m=float(spacing)))  # the paper preset's defaults
t0, c0 = time.perf_counter(), time.process_time()
res = ingest_log(log, out, cfg, "bench")
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
sys.stdout.write(json.dumps({"keyframes": res.keyframes, "bytes_read": res.bytes_read, "wall_s": wall, "cpu_s": cpu,
                             "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}) + "\n")
"""


def _drop_caches() -> bool:
    try:
        subprocess.run(["sync"], check=False)
        Path("/proc/sys/vm/drop_caches").write_text("3\n")
        return True
    except OSError:
        return False


def measure_log(log: Path, work_dir: Path, repeats: int = 1, spacing_m: float = 5.0, drop_caches: bool = False) -> dict:
    """Ingest ``log`` (paper preset, ``spacing_m``) and ``cat`` it, alternately, ``repeats`` times; medians."""
    cats, runs = [], []
    for r in range(repeats):
        if drop_caches:
            _drop_caches()
        t0 = time.perf_counter()
        subprocess.run(["cat", str(log)], stdout=subprocess.DEVNULL, check=True)
        cats.append(time.perf_counter() - t0)
        if drop_caches:
            _drop_caches()
        out = Path(work_dir) / f"shards-{log.stem}-{r}"
        proc = subprocess.run([sys.executable, "-c", _CHILD, str(log), str(out), str(spacing_m)],
                              capture_output=True, text=True, check=True)
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        shutil.rmtree(out, ignore_errors=True)
    size = log.stat().st_size
    wall, cat = float(np.median([r["wall_s"] for r in runs])), float(np.median(cats))
    return {
        "file": log.name, "file_size_bytes": size, "keyframes": runs[0]["keyframes"],
        "bytes_read": runs[0]["bytes_read"], "bytes_read_ratio": round(runs[0]["bytes_read"] / size, 4),
        "ingest_wall_s": round(wall, 3), "keyframes_per_s": round(runs[0]["keyframes"] / wall, 2),
        # CPU seconds (all threads) per keyframe: what a loaded machine's wall time hides
        "ingest_cpu_s": round(float(np.median([r["cpu_s"] for r in runs])), 3),
        "keyframes_per_cpu_s": round(runs[0]["keyframes"] / float(np.median([r["cpu_s"] for r in runs])), 2),
        "cat_wall_s": round(cat, 3), "ingest_over_cat": round(wall / cat, 2),
        "peak_rss_mb": round(max(r["peak_rss_mb"] for r in runs), 1),
    }


def bench_ingest(work_dir: Path, size_gb: float = 1.0, repeats: int = 1, keep: bool = False,
                 drop_caches: bool = False, extra_logs: tuple[Path, ...] = ()) -> dict:
    """Write the bench drive (uncompressed and zstd) under ``work_dir`` and measure; see module docstring."""
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    logs = {"uncompressed": work_dir / "bench_ingest.mcap", "zstd": work_dir / "bench_ingest_zstd.mcap"}
    written = {k: write_bench_mcap(p, size_gb, compression="none" if k == "uncompressed" else "zstd")
               for k, p in logs.items()}
    figures: dict = {"frames": written["uncompressed"]["frames"], "repeats": repeats,
                     "page_cache": "dropped before each run" if drop_caches else "left as it is (warm after writing)"}
    for k, p in logs.items():
        figures[k] = measure_log(p, work_dir, repeats, 5.0, drop_caches)
    figures["zstd_every_frame_a_keyframe"] = measure_log(logs["zstd"], work_dir, repeats, 1.0, drop_caches)
    for p in extra_logs:
        figures[Path(p).name] = measure_log(Path(p), work_dir, repeats, 5.0, drop_caches)
    comp = time_completion(repeats=50)
    figures["completion_ms_per_800x128_crop"] = comp["completion_ms_median"]
    figures["fov_transform_ms_median"] = comp["fov_transform_ms_median"]
    if not keep:
        for p in logs.values():
            p.unlink(missing_ok=True)
    return figures
