"""`modalink simulate`: a drive through the procedural town into an MCAP (ROS 2 CDR) or a ROS 1 bag."""
from __future__ import annotations

import os
from pathlib import Path

import click

from pipeline.outputs import check_outputs


def _default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


@click.command(name="simulate")
@click.option("--town", type=int, default=0, show_default=True, help="Town seed (same seed, same town).")
@click.option("--drive", type=int, default=0, show_default=True,
              help="Drive number: 0 maps, 1 overlaps it (other start, lane, speed, light, parked cars), "
                   "2 is drive 0 reversed, 3+ seeded random loops.")
@click.option("--out", "out_path", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="Output log: FILE.mcap (ROS 2 CDR) or FILE.bag (ROS 1).")
@click.option("--seconds", type=float, default=None, help="Drive duration (default: --length-m, else one lap).")
@click.option("--length-m", type=float, default=None, help="Distance to drive (laps the route as needed).")
@click.option("--speed", "speed_mps", type=float, default=10.0, show_default=True, help="Cruise speed (m/s).")
@click.option("--rate", "rate_hz", type=float, default=10.0, show_default=True,
              help="Camera and LiDAR rate (Hz); e.g. 2 at 10 m/s gives a frame every 5 m.")
@click.option("--odom-rate", "odom_rate_hz", type=float, default=100.0, show_default=True,
              help="Ground-truth /odom and /tf rate (Hz).")
@click.option("--width", type=int, default=621, show_default=True, help="Image width (px); fx = 0.58 * width.")
@click.option("--height", type=int, default=188, show_default=True, help="Image height (px).")
@click.option("--azimuth-res", "azimuth_res_deg", type=float, default=0.2, show_default=True,
              help="LiDAR azimuth step (deg); 64 beams from +2 to -24.8 deg.")
@click.option("--compressed", is_flag=True, help="Write jpeg CompressedImage instead of rgb8 Image.")
@click.option("--jpeg-quality", type=int, default=90, show_default=True)
@click.option("--compression", type=click.Choice(["none", "lz4", "zstd"]), default="zstd", show_default=True,
              help="MCAP chunk compression (ROS 1 bags: none or lz4; zstd writes an uncompressed bag).")
@click.option("--no-shadows", is_flag=True, help="Skip the sun's shadow rays (faster, flatter images).")
@click.option("--no-gps", is_flag=True, help="Do not write the noisy /gps/fix NavSatFix topic.")
@click.option("--gnss-noise-m", type=click.FloatRange(min=0.0), default=0.0, show_default=True,
              help="GNSS error model: slow bias of this RMS (m, Gauss-Markov) plus multipath jumps; 0 = ~1 m.")
@click.option("--workers", type=click.IntRange(min=1), default=None, help="Render processes (default: min(2, CPUs)).")
@click.option("--preview", "preview_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also save a contact sheet PNG: a few frames with the LiDAR projected, coloured by range.")
@click.option("--preview-frames", type=click.IntRange(min=1), default=6, show_default=True)
@click.pass_obj
def command(ui, town, drive, out_path, seconds, length_m, speed_mps, rate_hz, odom_rate_hz, width, height,
            azimuth_res_deg, compressed, jpeg_quality, compression, no_shadows, no_gps, workers, preview_path,
            preview_frames, gnss_noise_m=0.0) -> None:
    """Simulate a drive through a seeded procedural town with a camera, a 64-beam LiDAR and ground truth.

    \b
    Examples:
      modalink simulate --town 0 --drive 0 --out town0_drive0.mcap
      modalink simulate --town 0 --drive 1 --out town0_drive1.mcap --rate 2 --preview sheet.png
      modalink simulate --drive 1 --out drive1.bag --seconds 20 --compressed
    """
    from stages.io.atomic import write_bytes_atomic
    from stages.simulate.drive import PreviewCollector, SimulateConfig, build_world, write_drive
    from stages.simulate.writer import log_format, open_sink

    import time

    import numpy as np

    log_format(out_path)
    check_outputs([("--out", out_path), ("--preview", preview_path)])
    if compression == "zstd" and out_path.suffix.lower() == ".bag":
        compression = "none"
    cfg = SimulateConfig(town=town, drive=drive, seconds=seconds, length_m=length_m, speed_mps=speed_mps,
                         rate_hz=rate_hz, odom_rate_hz=odom_rate_hz, width=width, height=height,
                         azimuth_res_deg=azimuth_res_deg, compressed=compressed, jpeg_quality=jpeg_quality,
                         compression=compression, shadows=not no_shadows, gps=not no_gps,
                         gnss_noise_m=gnss_noise_m).validate()
    t0 = time.perf_counter()
    world = build_world(cfg)
    n = len(world.lidar_ns)
    ui.detail(f"town {town}: {world.town.size_m[0]:.0f} x {world.town.size_m[1]:.0f} m, route lap {world.lap_m:.0f} m")
    collector = PreviewCollector(world, preview_frames) if preview_path else None
    with open_sink(out_path, compression=compression) as sink, ui.progress(n, "simulate", unit="frame") as update:
        counts = write_drive(world, sink, workers=workers or _default_workers(), on_frame=collector, progress=update)
    wall = time.perf_counter() - t0
    length = float(np.interp(world.duration_s, world.traj.t_s, world.traj.s_m))
    size_mb = out_path.stat().st_size / 1e6
    ui.info(f"wrote {out_path}: {n} frames (camera + LiDAR at {rate_hz:g} Hz), {world.duration_s:.1f} s, "
            f"{length:.0f} m driven, {sum(counts.values())} messages, {size_mb:.1f} MB in {wall:.1f} s "
            f"({n / wall if wall > 0 else 0:.1f} frames/s)")
    if collector is not None:
        write_bytes_atomic(preview_path, collector.png())
        ui.info(f"wrote {preview_path}: {len(collector.tiles)} frames with the LiDAR projected")
