"""Simulator bench: frames per second at the default resolution (camera image + LiDAR scan per frame,
written to an MCAP), the CPU time per frame by sensor, and the time to write a 2 km drive.

Returns figures; prints nothing. The machine's load average is reported beside the figures, since on a
shared machine wall-clock rates fall with the load while CPU time per frame does not.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np


def _cpu_ms_per_frame(world, frames: list[int]) -> dict[str, float]:
    from stages.simulate.drive import T_BASE_CAM, T_BASE_LIDAR

    cam = lid = 0.0
    for k in frames:
        T_c = world.T_world_base(world.camera_ns[k])[0] @ T_BASE_CAM
        T_l = world.T_world_base(world.lidar_ns[k])[0] @ T_BASE_LIDAR
        t0 = time.process_time()
        world.camera.render(T_c, np.random.default_rng(k))
        t1 = time.process_time()
        world.lidar.scan(T_l, np.random.default_rng(k))
        t2 = time.process_time()
        cam += t1 - t0
        lid += t2 - t1
    n = max(len(frames), 1)
    return {"camera_cpu_ms": 1000 * cam / n, "lidar_cpu_ms": 1000 * lid / n, "frame_cpu_ms": 1000 * (cam + lid) / n}


def bench_simulate(work_dir: Path, seconds: float = 20.0, workers: int = 2, length_m: float = 2000.0,
                   rate_2km_hz: float = 2.0, keep: bool = False, skip_2km: bool = False, quick: bool = False) -> dict:
    """Measure the simulator; ``work_dir`` receives the logs (deleted unless ``keep``).

    ``quick``: a 6 s drive and a 400 m long drive instead (for `bench all --quick`).
    """
    if quick:
        seconds, length_m = min(seconds, 6.0), min(length_m, 400.0)
    from stages.simulate.drive import SimulateConfig, build_world, simulate_drive
    from stages.simulate.town import build_town

    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    town = build_town(0)
    town_s = time.perf_counter() - t0
    cfg = SimulateConfig(town=0, drive=0, seconds=seconds)
    world = build_world(cfg, town=town)
    cpu = _cpu_ms_per_frame(world, list(range(5, min(len(world.lidar_ns), 45), 4)))
    figures: dict = {
        "machine": {"cpus": os.cpu_count(), "load_avg_1min_before": round(os.getloadavg()[0], 2)},
        "town": {"seed": 0, "size_m": [round(v, 1) for v in town.size_m], "triangles": int(len(world.scene.mesh.faces)),
                 "build_s": round(town_s, 2), "route_lap_m": {}},
        "default_resolution": {"width": cfg.width, "height": cfg.height, "lidar_rays_per_scan": 64 * 1800},
        "cpu_per_frame": cpu,
    }
    from stages.simulate.route import drive_plan, lane_path

    for d in (0, 1, 2):
        figures["town"]["route_lap_m"][f"drive{d}"] = round(lane_path(town, drive_plan(town, d)).length_m, 1)
    for w in sorted({1, workers}):
        out = work_dir / f"bench_frames_w{w}.mcap"
        s = simulate_drive(cfg, out, workers=w, town=town)
        figures[f"workers_{w}"] = {
            "frames": s.frames, "wall_s": round(s.wall_s, 2), "frames_per_s": round(s.frames_per_s, 2),
            "mb_per_frame": round(s.bytes / 1e6 / max(s.frames, 1), 2),
        }
        if not keep:
            out.unlink()
    if not skip_2km:
        cfg2 = SimulateConfig(town=0, drive=0, length_m=length_m, rate_hz=rate_2km_hz)
        out = work_dir / "bench_2km.mcap"
        s = simulate_drive(cfg2, out, workers=workers, town=town)
        best = max(figures[f"workers_{w}"]["frames_per_s"] for w in sorted({1, workers}))
        figures["drive_2km"] = {
            "length_m": round(s.length_m, 1), "duration_s": round(s.duration_s, 1), "rate_hz": rate_2km_hz,
            "frames": s.frames, "write_s": round(s.wall_s, 1), "size_gb": round(s.bytes / 1e9, 3),
            "workers": workers,
            "estimated_write_s_at_10hz": round(s.duration_s * 10.0 / best, 1) if best > 0 else None,
        }
        if not keep:
            out.unlink()
    figures["machine"]["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
    return figures
