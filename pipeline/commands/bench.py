"""`modalink bench ...`: performance figures (median of repeats, ratios against a baseline measured in the
same run). Benchmarks are not tests. Each subcommand calls a ``stages.bench.<area>`` function that returns
a dict of figures; this module only prints them (and writes them as JSON with ``--json``).

Engineers: add a subcommand per area below; keep the figure functions in stages/bench/.
"""
from __future__ import annotations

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
@click.option("--size-gb", type=click.FloatRange(min=0.001, max=1e4), default=1.0, show_default=True, help="Size of the MCAP the bench writes.")
@click.option("--work-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("bench-out"), show_default=True)
@click.option("--repeats", type=int, default=1, show_default=True)
@click.option("--keep", is_flag=True, help="Keep the written MCAP.")
@click.option("--drop-caches", is_flag=True, help="Drop the page cache (machine-wide, root) before each cat and ingest.")
@click.option("--log", "extra_logs", multiple=True, type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Also measure this MCAP (repeatable), e.g. a kitti2mcap recording.")
@json_option
def ingest_bench(size_gb: float, work_dir: Path, repeats: int, keep: bool, drop_caches: bool,
                 extra_logs: tuple[Path, ...], json_path: Path | None) -> None:
    """Ingest of an uncompressed and a zstd MCAP of one drive vs `cat`: bytes read, keyframes/s, peak RSS."""
    from stages.bench.ingest import bench_ingest

    emit(bench_ingest(work_dir, size_gb, repeats, keep, drop_caches, extra_logs), json_path)


@command.command(name="all")
@click.option("--quick", is_flag=True, help="Small sizes (minutes on 2 cores) instead of the full figures.")
@click.option("--only", multiple=True, metavar="KEY", help="Run only these figures (repeatable), e.g. --only large_map.")
@click.option("--work-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("bench-out"), show_default=True)
@click.option("--workspace", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Workspace whose map/model the map figures use (default: $MODALINK_WORKSPACE or none).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=Path("bench-report.json"),
              show_default=True, help="The JSON report to write.")
def all_bench(quick: bool, only: tuple[str, ...], work_dir: Path, workspace: Path | None, json_path: Path) -> None:
    """Every stage's figures in one run -> one JSON report (missing stages: "not available")."""
    import os

    from pipeline.bench_suite import run_all
    from stages.io.atomic import write_json_atomic

    ws = workspace or (Path(os.environ["MODALINK_WORKSPACE"]) if os.environ.get("MODALINK_WORKSPACE") else None)

    def show(key: str, res: dict) -> None:
        status = res["status"] + (f" ({res.get('bench_s', 0):.1f} s)" if res["status"] != "not available" else "")
        click.echo(f"== {key}: {status}")
        if res["status"] == "ok":
            emit(res["figures"], None)
        else:
            click.echo(f"   {res.get('reason') or res.get('error')}")

    report = run_all(work_dir, quick, only, ws, on_entry=show)
    write_json_atomic(json_path, report)
    click.echo(f"wrote {json_path} ({report['total_s']:.0f} s)")


@command.command(name="ray")
@click.option("--logs", "n_logs", type=int, default=4, show_default=True, help="Simulated logs to ingest.")
@click.option("--seconds", type=float, default=4.0, show_default=True, help="Length of each simulated drive.")
@click.option("--work-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("bench-out") / "ray", show_default=True)
@json_option
def ray_bench(n_logs: int, seconds: float, work_dir: Path, json_path: Path | None) -> None:
    """Ray scaling: ingest of simulated logs on Ray and the local pool, 1 vs 2 workers."""
    from pipeline.bench_suite import ray_scaling

    emit(ray_scaling(work_dir, n_logs, seconds), json_path)


@command.command(name="large-map")
@click.option("--keyframes", "n_keyframes", type=int, default=1_000_000, show_default=True)
@click.option("--workspace", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Workspace with a map + model to fit the descriptor distribution to (default: synthetic).")
@click.option("--map", "map_ref", default=None, metavar="NAME[@vNNNN]")
@click.option("--distractors", type=int, default=None, help="Synthetic keyframes added around the real map (default: --keyframes).")
@json_option
def large_map_bench(n_keyframes: int, workspace: Path | None, map_ref: str | None, distractors: int | None,
                    json_path: Path | None) -> None:
    """Compact index at 1M keyframes (memory, latency, ANN recall) and its recall@1 loss on a real map."""
    from pipeline.bench_suite import large_map

    emit(large_map(n_keyframes, str(workspace) if workspace else None, map_ref, distractors), json_path)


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


@command.command(name="search")
@click.option("--keyframes", "n_keyframes", type=int, multiple=True, default=(10_000, 100_000), show_default=True,
              help="Map sizes (repeatable).")
@click.option("--dim", type=int, default=17408, show_default=True, help="Descriptor dimension (paper preset: 17408).")
@click.option("--compact-dim", type=int, default=256, show_default=True)
@click.option("--queries", "n_queries", type=int, default=200, show_default=True)
@click.option("--threads", type=int, default=0, help="faiss threads (default: one per core).")
@click.option("--no-flat", is_flag=True, help="Skip the flat index (it needs keyframes x dim x 4 bytes of RAM).")
@click.option("--quick", is_flag=True, help="One 10k map, 100 queries.")
@json_option
def search_bench(n_keyframes, dim, compact_dim, n_queries, threads, no_flat, quick, json_path) -> None:
    """Map search: per-query latency, map RAM and recall@1 of flat vs compact (synthetic descriptors)."""
    from stages.bench.search import bench_search

    emit(bench_search(tuple(n_keyframes), dim=dim, compact_dim=compact_dim, n_queries=n_queries, threads=threads,
                      flat=not no_flat, quick=quick, on_progress=lambda m: click.echo(m, err=True) if m.endswith("done") else None),
         json_path)


@command.command(name="localize")
@click.option("--work-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("bench-out") / "localize", show_default=True)
@click.option("--workspace", type=click.Path(file_okay=False), default=None, help="Use this workspace's map and model (default: untrained presets, random map).")
@click.option("--map", "map_ref", default=None, metavar="NAME[@vNNNN]")
@click.option("--seconds", type=float, default=8.0, show_default=True, help="Length of the simulated query drive.")
@click.option("--quick", is_flag=True, help="Tiny preset only, 4 s drive.")
@click.option("--preset", "presets", multiple=True, type=click.Choice(["tiny", "paper"]), default=("tiny", "paper"),
              show_default=True, help="Untrained presets to time (repeat the option for several).")
@click.option("--repeats", type=int, default=3, show_default=True, help="Timed repeats per case (median reported).")
@json_option
def localize_bench(work_dir: Path, workspace, map_ref, seconds: float, quick: bool, presets, repeats: int,
                   json_path: Path | None) -> None:
    """End-to-end localize ms per query (read, FoV crop, encode, search, smoother), one-view vs two-view maps."""
    from stages.bench.localize import bench_localize

    emit(bench_localize(work_dir, quick=quick, workspace=workspace, map_ref=map_ref, seconds=seconds,
                        presets=tuple(presets), repeats=repeats), json_path)


@command.command(name="encode")
@click.option("--preset", "preset_name", type=click.Choice(["paper", "tiny"]), default="paper", show_default=True,
              help="Preset whose encode speed is measured (training images/s is measured for both).")
@click.option("--batch", type=click.IntRange(min=1), default=8, show_default=True, help="Images per encode batch.")
@click.option("--repeats", type=int, default=5, show_default=True, help="Timed repeats (median reported).")
@click.option("--threads", type=int, default=None, help="torch threads (default: torch's choice).")
@click.option("--no-train", is_flag=True, help="Skip the training images/s figures.")
@click.option("--quick", is_flag=True, help="Fewer repeats and steps.")
@json_option
def encode_bench(preset_name: str, batch: int, repeats: int, threads: int | None, no_train: bool, quick: bool,
                 json_path: Path | None) -> None:
    """Encoder images/s: eager fp32 vs channels_last / bf16 (same run), and training images/s per preset."""
    import torch

    from pipeline.config import preset
    from stages.bench.encode import bench_encode

    if threads:
        torch.set_num_threads(threads)
    configs = {name: preset(name) for name in ("paper", "tiny")}
    emit(bench_encode(preset_name, batch=batch, repeats=repeats, quick=quick, configs=configs, train=not no_train), json_path)


@command.command(name="incremental")
@click.option("--existing", "n_existing", type=int, default=100_000, show_default=True, help="Keyframes of the existing map (synthetic descriptors).")
@click.option("--new", "n_new", type=int, default=240, show_default=True, help="Keyframes of the added drive (encoded by the tiny model).")
@click.option("--kind", "kinds", multiple=True, type=click.Choice(["flat", "compact"]), help="Index kinds (default: both).")
@click.option("--work-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("bench-out") / "incremental", show_default=True)
@click.option("--batch-size", type=int, default=64, show_default=True, help="build-map batch size (= descriptor row-group size).")
@click.option("--quick", is_flag=True, help="20k existing keyframes, a 60-keyframe drive.")
@json_option
def incremental_bench(n_existing: int, n_new: int, kinds, work_dir: Path, batch_size: int, quick: bool, json_path: Path | None) -> None:
    """Add one drive to a large map (incremental version) vs a full rebuild: seconds, speed-up, search answers."""
    from stages.bench.incremental import bench_incremental

    emit(bench_incremental(work_dir, n_existing=n_existing, n_new=n_new, kinds=tuple(kinds) or ("flat", "compact"),
                           batch_size=batch_size, quick=quick, on_progress=lambda m: click.echo(m, err=True)), json_path)
