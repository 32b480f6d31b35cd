"""`modalink ingest LOG...`: drive logs -> keyframe shards in the workspace."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.config import config_from_options, config_options, with_section, workspace_option
from pipeline.workspace import Workspace, check_name
from schemas.errors import ConfigError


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
@click.option("--drive-id", default=None, help="Drive id for a single log (default: from the file or folder name).")
@click.option("--spacing-m", type=float, default=None, help="Keyframe spacing in metres (default 5.0, the paper).")
@source_options
@config_options
@click.pass_obj
def command(ui, logs, workspace, drive_id, spacing_m, camera_topic, lidar_topic, pose_topic, camera_info_topic,
            world_frame, preset, config_path, overrides) -> None:
    """Stream drive logs (MCAP, ROS 1 .bag, ROS 2 bag folder, KITTI raw folder) into 5 m keyframe shards.

    \b
    Examples:
      modalink ingest drive.mcap
      modalink ingest a.bag b.mcap --workspace ws
      modalink ingest ../shared/data/kitti-raw-0013/2011_09_26/2011_09_26_drive_0013_sync
    """
    from stages.ingest.run import ingest_log
    from stages.sources.open import drive_id_for

    cfg = config_from_options(preset, config_path, overrides)
    cfg = with_section(cfg, "source", **source_overrides(camera_topic, lidar_topic, pose_topic, camera_info_topic, world_frame))
    cfg = with_section(cfg, "keyframes", spacing_m=spacing_m)
    if drive_id and len(logs) > 1:
        raise ConfigError("--drive-id names one drive; give one log with it, or let ids come from file names")
    ws = Workspace.resolve(workspace)
    ids = [check_name(drive_id, "drive") if drive_id else drive_id_for(Path(p)) for p in logs]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise ConfigError(f"several logs map to drive id {', '.join(dupes)}; ingest them in separate calls with --drive-id")
    total_kf = 0
    for log_path, did in zip(logs, ids):
        with ui.progress(None, desc=f"ingest {did}", unit="kf") as update:
            result = ingest_log(Path(log_path), ws.shard_dir(did), cfg, did,
                                on_plan=lambda n, _u=update: _u(0, total=n), on_keyframe=lambda _u=update: _u(1))
        for w in result.warnings:
            ui.warn(f"{log_path}: {w}")
        if result.up_to_date:
            ui.info(f"{did}: up to date ({result.keyframes} keyframes in {result.shard_dir})")
            total_kf += result.keyframes
            continue
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(result.skipped.items())) or "none"
        mb_s = result.bytes_read / 1e6 / max(result.wall_s, 1e-9)
        ui.info(f"{did}: {result.keyframes} keyframes, {result.manifest['drive_length_m']:.1f} m, skipped: {skipped}; "
                f"{result.bytes_read / 1e6:.1f} MB read in {result.wall_s:.1f} s ({mb_s:.1f} MB/s, "
                f"{result.keyframes / max(result.wall_s, 1e-9):.1f} keyframes/s) -> {result.shard_dir}")
        total_kf += result.keyframes
    if len(logs) > 1:
        ui.info(f"{len(logs)} logs, {total_kf} keyframes in {ws.shards_dir}")
