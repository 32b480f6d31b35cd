"""`modalink ingest LOG...`: drive logs -> keyframe shards in the workspace."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.config import config_from_options, config_options, with_section, workspace_option
from pipeline.executors.cli_options import executor_options
from pipeline.workspace import Workspace, check_name
from schemas.errors import ConfigError, InputError


def source_options(f):
    """--camera-topic / --lidar-topic / --pose-topic / --camera-info-topic / --world-frame."""
    for name, help_text in [
        ("--world-frame", "World frame of the trajectory (default: the pose source's parent frame)."),
        ("--camera-info-topic", "CameraInfo topic when several fit."),
        ("--pose-topic", "Pose topic (Odometry, PoseStamped, NavSatFix) when several fit."),
        ("--lidar-topic", "PointCloud2 topic when several fit."),
        ("--camera-topic", "Image/CompressedImage topic when several fit."),
    ]:
        f = click.option(name, default=None, help=help_text)(f)
    return f


def source_overrides(camera_topic, lidar_topic, pose_topic, camera_info_topic, world_frame) -> dict:
    """The SourceConfig fields given on the command line."""
    return dict(camera_topic=camera_topic, lidar_topic=lidar_topic, pose_topic=pose_topic,
                camera_info_topic=camera_info_topic, world_frame=world_frame)


@click.command(name="ingest")
@click.argument("logs", nargs=-1, required=True, type=click.Path(path_type=Path))
@workspace_option
@click.option("--drive-id", "drive_ids", multiple=True,
              help="Drive id of the log; repeat it once per log, in the logs' order (default: from the file or folder name).")
@click.option("--spacing-m", type=float, default=None, help="Keyframe spacing in metres (default 5.0, the paper).")
@click.option("--verify", is_flag=True, help="First read and check every record and CRC of each MCAP file.")
@source_options
@executor_options
@config_options
@click.pass_obj
def command(ui, logs, workspace, drive_ids, spacing_m, verify, camera_topic, lidar_topic, pose_topic, camera_info_topic,
            world_frame, executor, ray_address, workers, preset, config_path, overrides) -> None:
    """Stream drive logs (MCAP, ROS 1 .bag, ROS 2 bag folder, KITTI raw folder) into 5 m keyframe shards.

    \b
    Examples:
      modalink ingest drive.mcap
      modalink ingest a.bag b.mcap --workspace ws
      modalink ingest 2011_09_26/2011_09_26_drive_0013_sync     # an unpacked KITTI raw drive
      modalink ingest logs/*.mcap --executor ray --ray-address auto
      modalink ingest drive.mcap --verify
      modalink ingest a.mcap b.mcap --drive-id north_loop --drive-id south_loop
    """
    from pipeline.executors import get_executor
    from pipeline.executors.ingest_tasks import run_ingest

    cfg = config_from_options(preset, config_path, overrides)
    cfg = with_section(cfg, "source", **source_overrides(camera_topic, lidar_topic, pose_topic, camera_info_topic, world_frame))
    cfg = with_section(cfg, "keyframes", spacing_m=spacing_m)
    ids = log_drive_ids(logs, drive_ids)
    ws = Workspace.resolve(workspace)
    if verify:
        from pipeline.commands.ingest_verify import verify_logs

        verify_logs(ui, logs)
    total_kf = 0
    log_of = dict(zip(ids, logs))
    failed = []

    def report(res) -> None:
        nonlocal total_kf
        log_path, did, result = log_of[res.name], res.name, res.value
        if not res.ok:
            failed.append(res)
            if len(logs) > 1:
                ui.warn(f"{log_path}: failed after {res.attempts} attempt(s): {res.error}")
            return
        for w in result.warnings:
            ui.warn(f"{log_path}: {w}")
        if result.remade_reason:
            ui.info(f"{did}: shard set re-made: {result.remade_reason}")
        ui.info(result_line(did, result))
        total_kf += result.keyframes

    # One log per task; a failed log is retried once, then reported by name while the others finish.
    with get_executor(executor, ray_address, workers) as ex:
        if ex.runs_inline(len(logs)):
            for log_path, did in zip(logs, ids):
                with ui.progress(None, desc=f"ingest {did}", unit="kf") as update:
                    [res] = run_ingest([(log_path, did)], ws.shards_dir, cfg, ex,
                                       on_plan=lambda n, _u=update: _u(0, total=n), on_keyframe=lambda _u=update: _u(1))
                report(res)
        else:
            with ui.progress(len(logs), desc=f"ingest ({ex.name}, {min(ex.workers, len(logs))} workers)", unit="log") as update:
                run_ingest(list(zip(logs, ids)), ws.shards_dir, cfg, ex, on_result=lambda r: (update(1), report(r)))
    if len(logs) > 1:
        ui.info(f"{len(logs)} logs, {total_kf} keyframes in {ws.shards_dir}")
    if failed:
        if len(logs) == 1 and failed[0].exc is not None:
            raise failed[0].exc  # one log: its own error (line or --debug traceback), as without an executor
        names = ", ".join(f"{r.name} ({log_of[r.name]})" for r in failed)
        raise InputError(f"{len(failed)} of {len(logs)} logs failed: {names}; the other logs were ingested; "
                         f"fix or drop the failed logs and run again")


def log_drive_ids(logs, drive_ids) -> list[str]:
    """The drive id of each log: ``--drive-id`` in the logs' order, else from each file or folder name."""
    from stages.sources.open import drive_id_for

    if drive_ids and len(drive_ids) != len(logs):
        raise ConfigError(f"{len(drive_ids)} --drive-id for {len(logs)} logs: give one per log, in the logs' order, "
                          "or none to take ids from the file names")
    ids = [check_name(d, "drive") for d in drive_ids] if drive_ids else [drive_id_for(Path(p)) for p in logs]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise ConfigError(f"several logs map to drive id {', '.join(dupes)}; ingest them in separate calls with --drive-id")
    return ids


def result_line(drive_id: str, result) -> str:
    """One log's summary line: keyframes, length, what was skipped, bytes read and speed (or "up to date")."""
    if result.up_to_date:
        return f"{drive_id}: up to date ({result.keyframes} keyframes in {result.shard_dir})"
    skipped = ", ".join(f"{k} {v}" for k, v in sorted(result.skipped.items())) or "none"
    wall = max(result.wall_s, 1e-9)
    return (f"{drive_id}: {result.keyframes} keyframes, {result.manifest['drive_length_m']:.1f} m, skipped: {skipped}; "
            f"{result.bytes_read / 1e6:.1f} MB read in {result.wall_s:.1f} s ({result.bytes_read / 1e6 / wall:.1f} MB/s, "
            f"{result.keyframes / wall:.1f} keyframes/s) -> {result.shard_dir}")
