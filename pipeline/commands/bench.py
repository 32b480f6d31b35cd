"""`modalink bench ...`: performance figures (median of repeats, ratios against a baseline measured in the
same run). Benchmarks are not tests. Each subcommand calls a ``stages.bench.<area>`` function that returns
a dict of figures; this module only prints them (and writes them as JSON with ``--json``).

Engineers: add a subcommand per area below; keep the figure functions in stages/bench/.
"""
from __future__ import annotations

import json
from pathlib import Path

import click


def emit(figures: dict, json_path: Path | None) -> None:
    """Print figures as aligned `key: value` lines; optionally write them as JSON (atomically)."""
    from stages.io.atomic import write_json_atomic

    def walk(prefix: str, obj: object) -> None:
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        else:
            click.echo(f"{prefix}: {obj:.4g}" if isinstance(obj, float) else f"{prefix}: {obj}")

    walk("", figures)
    if json_path:
        write_json_atomic(json_path, figures)
        click.echo(f"wrote {json_path}")


json_option = click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
                           help="Also write the figures to this JSON file.")


@click.group(name="bench")
def command() -> None:
    """Performance figures for each stage (not tests)."""


@command.command(name="ingest")
@click.option("--size-gb", type=float, default=1.0, show_default=True, help="Size of the MCAP the bench writes.")
@click.option("--work-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("bench-out"), show_default=True)
@click.option("--repeats", type=int, default=1, show_default=True)
@click.option("--keep", is_flag=True, help="Keep the written MCAP.")
@json_option
def ingest_bench(size_gb: float, work_dir: Path, repeats: int, keep: bool, json_path: Path | None) -> None:
    """Ingest of a >= 1 GB uncompressed MCAP vs `cat`, bytes read, keyframes/s, peak RSS, completion ms."""
    from stages.bench.ingest import bench_ingest

    emit(bench_ingest(work_dir, size_gb, repeats, keep), json_path)


@command.command(name="simulate")
@click.option("--seconds", type=float, default=20.0, show_default=True,
              help="Length of the frames/s drive (10 Hz, default resolution).")
@click.option("--workers", type=int, default=2, show_default=True, help="Render processes (also timed with 1).")
@click.option("--length-m", type=float, default=2000.0, show_default=True, help="Length of the timed long drive.")
@click.option("--rate-2km", "rate_2km_hz", type=float, default=2.0, show_default=True,
              help="Camera/LiDAR rate of the long drive (the demo's 2 Hz: a frame per 5 m at 10 m/s).")
@click.option("--skip-2km", is_flag=True, help="Only the frames/s figures.")
@click.option("--work-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("bench-out"), show_default=True)
@click.option("--keep", is_flag=True, help="Keep the written logs.")
@json_option
def simulate_bench(seconds: float, workers: int, length_m: float, rate_2km_hz: float, skip_2km: bool,
                   work_dir: Path, keep: bool, json_path: Path | None) -> None:
    """Simulated frames/s (camera + LiDAR) at the default resolution, CPU ms per frame, 2 km drive write time."""
    from stages.bench.simulate import bench_simulate

    emit(bench_simulate(work_dir, seconds=seconds, workers=workers, length_m=length_m, rate_2km_hz=rate_2km_hz,
                        keep=keep, skip_2km=skip_2km), json_path)
