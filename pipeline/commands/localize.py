"""`modalink localize`: camera images of new drives -> poses.parquet against a versioned map."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.config import config_from_options, config_options, workspace_option
from pipeline.executors.cli_options import executor_options
from pipeline.workspace import Workspace
from schemas.errors import ConfigError, WorkspaceError


def parse_metres(value: str | None) -> float | None:
    """'5m' / '5' / '2.5 m' -> metres."""
    if value is None:
        return None
    s = value.strip().lower().removesuffix("m").strip()
    try:
        v = float(s)
    except ValueError:
        raise ConfigError(f"--keyframes {value!r}: expected a distance like 5m") from None
    if not v > 0:
        raise ConfigError(f"--keyframes {value!r}: the spacing must be > 0 m")
    return v


def parse_window(value: str | None) -> int | None:
    """``--sequence``: 'auto' -> -1 (derived from the frame rate), else a frame count >= 0."""
    if value is None:
        return None
    if value.strip().lower() == "auto":
        return -1
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"--sequence {value!r}: expected a number of frames or 'auto'") from None


def check_window(window: int, where: str) -> int:
    """A window is 'auto' (-1) or >= 0 frames."""
    if window < -1:
        raise ConfigError(f"{where} must be >= 0 frames or 'auto' (-1), got {window}")
    return window


@click.command(name="localize")
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@workspace_option
@click.option("--map", "map_ref", default=None, metavar="NAME[@vNNNN]", help="Map (default: the only map, or 'default'; version: CURRENT).")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False, path_type=Path), help="poses.parquet to write.")
@click.option("--every", type=int, default=None, help="Query every Nth camera frame (default 1).")
@click.option("--keyframes", "keyframes", default=None, metavar="DIST", help="Query one frame per DIST of travel, e.g. 5m (needs the drive's poses).")
@click.option("--top-k", "top_k", type=int, default=None, help="Matches kept per query (default: config localize.top_k).")
@click.option("--sequence", "sequence", default=None, metavar="N|auto",
              help="Smooth matches over ~N camera frames along the map's drives and views (0: each image alone; "
                   "auto: ~20 keyframe spacings of travel at 10 m/s from the log's frame rate; default: config "
                   "localize.sequence_window = auto). The image's own match stays in image_* columns.")
@click.option("--sequence-mode", "sequence_mode", type=click.Choice(["smooth", "causal"]), default=None,
              help="smooth: each match from the whole drive (forward-backward); causal: from past frames only, as "
                   "online (default: config localize.sequence_mode).")
@click.option("--model", "model", default=None, metavar="NAME|FILE", help="Model (default: the one the map was built with).")
@click.option("--prior", "prior", type=click.Choice(["gnss", "none", "auto"]), default=None,
              help="gnss: search only map views near each image's GNSS fix (soft prior, global fallback); none: the "
                   "whole map; default (auto, config localize.prior): gnss when the log has GNSS and the map is georeferenced.")
@click.option("--camera-topic", default=None, help="Camera topic (default: found by message type).")
@executor_options
@config_options
@click.pass_obj
def command(ui, logs, workspace, map_ref, out, every, keyframes, top_k, sequence, sequence_mode, model, prior, camera_topic, executor, ray_address, workers,
            preset, config_path, overrides) -> None:
    """Localize each LOG's camera images (no LiDAR needed) and write poses.parquet."""
    from dataclasses import replace

    from pipeline.commands.build_map import resolve_model
    from pipeline.executors.encode_tasks import executor_encoder
    from stages.index.loaded import open_map
    from stages.index.store import resolve
    from stages.localize.poses_io import write_poses
    from stages.localize.run import build_poses_table, check_compatible, concat_columns, localize_log
    from stages.localize.window import sequence_params

    if every is not None and keyframes is not None:
        raise ConfigError("--every and --keyframes exclude each other; give one")
    cfg = config_from_options(preset, config_path, overrides)
    every = every if every is not None else cfg.localize.every
    spacing = parse_metres(keyframes) if keyframes is not None else (cfg.localize.keyframes_m if every == 1 else 0.0)
    top_k = top_k if top_k is not None else cfg.localize.top_k
    if top_k < 1:
        raise ConfigError(f"--top-k must be >= 1, got {top_k}")
    if sequence is not None:
        window = check_window(parse_window(sequence), "--sequence")
    else:
        window = check_window(cfg.localize.sequence_window, "localize.sequence_window")
    mode = sequence_mode or cfg.localize.sequence_mode
    seq = sequence_params(cfg.localize, window, mode)
    prior_mode, prior_params = prior_settings(cfg.localize, prior)
    ws = Workspace.resolve(workspace)
    folder, _ = resolve(ws.maps_dir, map_ref)  # CURRENT read once: later switches do not affect this run
    lmap = open_map(folder)
    m = lmap.manifest
    if model is None:
        if not (ws.model_dir(m.model_name) / "model.pt").is_file():
            raise WorkspaceError(f"map {m.name} {m.version} was built with model {m.model_name!r}, not in {ws.models_dir}; pass it with --model FILE")
        model = m.model_name
    model_path, _ = resolve_model(ws, model)
    # --executor: each batch runs whole on one pool worker or Ray actor (same batches: same bytes).
    encoder, _ = click.get_current_context().with_resource(executor_encoder(model_path, executor, ray_address, workers))
    check_compatible(lmap, encoder, preset)
    source = replace(cfg.source, camera_topic=camera_topic) if camera_topic else cfg.source
    span = "a window derived from each log's frame rate" if window < 0 else f"~{window} frames"
    how = f", sequence {'smoothing' if mode == 'smooth' else 'filter'} over {span}" if seq else ""
    from stages.localize.run import map_places

    views = len(set(lmap.view_yaw_deg.tolist()))
    size = f"{map_places(lmap)} keyframes" + (f" x {views} views" if views > 1 else "")
    ui.info(f"localizing {len(logs)} log(s) against map {m.name} {m.version} ({size}){how}")
    parts, windows = [], {}
    for log in logs:
        state, chosen = {}, []
        with ui.progress(None, f"localize {log.name}", unit="img") as update:
            cols, warnings = localize_log(log, lmap, encoder, source=source, fov=cfg.fov, every=every,
                                          keyframes_m=spacing, top_k=top_k, batch_size=cfg.localize.batch_size, sequence=seq,
                                          prior=prior_mode, prior_params=prior_params,
                                          on_total=lambda n: state.setdefault("n", n), on_progress=update,
                                          on_window=chosen.append)
        for w in warnings:
            ui.warn(w)
        errs = [e for e in cols["error_m"] if e is not None]
        med = f", median error {sorted(errs)[len(errs) // 2]:.1f} m" if errs else ""
        used = sum(1 for u in cols.get("prior_used", []) if u)
        gated = f", GNSS prior on {used}/{len(cols['stamp_ns'])}" if used else ""
        ui.info(f"  {log.name}: {len(cols['stamp_ns'])} queries ({cols['protocol'][0] if cols['protocol'] else '-'}){med}"
                f"{window_note(chosen[0]) if chosen else ''}{gated}")
        if chosen and cols["drive"]:
            windows[cols["drive"][0]] = chosen[0].frames
        parts.append(cols)
    table = build_poses_table(concat_columns(parts), lmap, top_k, max(window, 0), mode if seq else "",
                              sequence_windows=windows or None)
    write_poses(table, out)
    ui.info(f"wrote {out} ({table.num_rows} rows)")


def window_note(choice) -> str:
    """', sequence window N frames (from R Hz queries and S m keyframes)' for the per-log line."""
    if choice.query_rate_hz is None:
        return f", sequence window {choice.frames} frames"
    return (f", sequence window {choice.frames} frames (derived: {choice.query_rate_hz:.3g} Hz queries, "
            f"{choice.spacing_m:.3g} m keyframes)")


def prior_settings(lc, flag: str | None):
    """(mode, PriorParams) from ``--prior`` and the config's ``localize.prior_*``."""
    from stages.localize.prior import prior_params

    # a choice: --prior is a click.Choice, localize.prior a Literal checked at load
    return flag or lc.prior, prior_params(lc)
