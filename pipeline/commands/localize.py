"""`modalink localize`: camera images of new drives -> poses.parquet against a versioned map."""
from __future__ import annotations

from pathlib import Path

import click

from pipeline.config import config_from_options, config_options, workspace_option
from pipeline.executors.cli_options import executor_options
from pipeline.outputs import check_outputs, probe_writable
from pipeline.workspace import Workspace, foreign_map_note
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
    """A window is 'auto' (-1), 0 (each image alone) or >= 2 frames (one frame would be each image alone)."""
    if window < -1:
        raise ConfigError(f"{where} must be >= 0 frames or 'auto' (-1), got {window}")
    if window == 1:
        raise ConfigError(f"{where} 1: a one-frame window smooths nothing; give 0 (each image alone) or >= 2 frames")
    return window


def localize_config(cfg, every: int | None, keyframes: str | None, top_k: int | None, sequence: str | None,
                    sequence_mode: str | None, prior: str | None, camera_topic: str | None):
    """``cfg`` with localize's command-line options applied over its ``localize`` / ``source`` sections."""
    from dataclasses import replace

    from pipeline.config import with_section

    if every is not None and keyframes is not None:
        raise ConfigError("--every and --keyframes exclude each other; give one")
    lc = cfg.localize
    if keyframes is not None:
        every, spacing = 1, parse_metres(keyframes)
    else:
        every = every if every is not None else lc.every
        spacing = lc.keyframes_m
    top_k = top_k if top_k is not None else lc.top_k
    if top_k < 1:
        raise ConfigError(f"--top-k must be >= 1, got {top_k}")
    if sequence is not None:
        window = check_window(parse_window(sequence), "--sequence")
    else:
        window = check_window(lc.sequence_window, "localize.sequence_window")
    cfg = with_section(cfg, "localize", every=every, keyframes_m=spacing, top_k=top_k, sequence_window=window,
                       sequence_mode=sequence_mode or lc.sequence_mode, prior=prior or lc.prior)
    if camera_topic:
        cfg = replace(cfg, source=replace(cfg.source, camera_topic=camera_topic))
    return cfg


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
    from pipeline.commands.build_map import resolve_model
    from pipeline.executors.encode_tasks import executor_encoder
    from stages.index.store import resolve
    from stages.localize.api import LocalizePaths, localize
    from stages.localize.run import map_places

    cfg = localize_config(config_from_options(preset, config_path, overrides), every, keyframes, top_k, sequence,
                          sequence_mode, prior, camera_topic)
    ws = Workspace.resolve(workspace)
    folder, m = resolve(ws.maps_dir, map_ref)  # CURRENT read once: later switches do not affect this run
    check_outputs([("--out", out)], [("the log", log) for log in logs], ws, sealed=[folder.parent])
    probe_writable(out)
    if (note := foreign_map_note(folder, m.name)) is not None:
        ui.warn(note)
    if model is None:
        if not (ws.model_dir(m.model_name) / "model.pt").is_file():
            raise WorkspaceError(f"map {m.name} {m.version} was built with model {m.model_name!r}, not in {ws.models_dir}; pass it with --model FILE")
        model = m.model_name
    model_path, _ = resolve_model(ws, model)
    # --executor: each batch runs whole on one pool worker or Ray actor (same batches: same bytes).
    encoder, _ = click.get_current_context().with_resource(executor_encoder(model_path, executor, ray_address, workers))
    lc = cfg.localize
    span = "a window derived from each log's frame rate" if lc.sequence_window < 0 else f"~{lc.sequence_window} frames"
    how = f", sequence {'smoothing' if lc.sequence_mode == 'smooth' else 'filter'} over {span}" if lc.sequence_window else ""

    def on_map(lmap) -> None:
        views = len(set(lmap.view_yaw_deg.tolist()))
        size = f"{map_places(lmap)} keyframes" + (f" x {views} views" if views > 1 else "")
        ui.info(f"localizing {len(logs)} log(s) against map {m.name} {m.version} ({size}){how}")

    bars = []

    def on_log_start(log: Path):
        bar = ui.progress(None, f"localize {log.name}", unit="img")
        bars.append(bar)
        return bar.__enter__()

    def on_log_done(s) -> None:
        bars.pop().__exit__(None, None, None)
        for w in s.warnings:
            ui.warn(w)
        med = f", median error {s.median_error_m:.1f} m" if s.median_error_m is not None else ""
        gated = f", GNSS prior on {s.prior_used}/{s.queries}" if s.prior_used else ""
        ui.info(f"  {s.log.name}: {s.queries} queries ({s.protocol or '-'}){med}"
                f"{window_note(s.window) if s.window else ''}{gated}{centring_note(s.centring)}")

    try:
        res = localize(cfg, LocalizePaths(tuple(logs), folder, model_path, out), encoder=encoder,
                       check_preset=preset is not None, on_map=on_map, on_log_start=on_log_start, on_log_done=on_log_done)
    finally:
        while bars:
            bars.pop().__exit__(None, None, None)
    ui.info(f"wrote {res.out} ({res.rows} rows)")


def centring_note(choice) -> str:
    """', centred by the drive's mean' / why not (a short drive, a compact map); '' when switched off or
    the GNSS prior is used (its own note says so)."""
    if choice is None or choice.reason in ("off", "GNSS prior"):
        return ""
    if choice.centred:
        return ", searched centred by the drive's mean"
    if choice.reason == "short drive":
        return f", searched uncentred (queries span {choice.span_s:.0f} s < localize.drive_centring_min_s)"
    return f", searched uncentred ({choice.reason})"


def window_note(choice) -> str:
    """', sequence window N frames (from R Hz queries and S m keyframes)' for the per-log line."""
    if choice.query_rate_hz is None:
        return f", sequence window {choice.frames} frames"
    return (f", sequence window {choice.frames} frames (derived: {choice.query_rate_hz:.3g} Hz queries, "
            f"{choice.spacing_m:.3g} m keyframes)")
