"""The localize stage as one call: config and paths in, a result naming what it wrote.

``localize(cfg, LocalizePaths(...))`` reads each log's camera images, matches them against one map
version and writes poses.parquet (schemas/poses.py) atomically. Everything it does is set by
``cfg.localize`` (query spacing, top-k, sequence window and mode, GNSS prior), ``cfg.source`` (which
camera topic) and ``cfg.fov``. The caller resolves the map version (CURRENT read once) and the model
file; it may pass a pooled encoder (the executors' process pool or Ray actors), otherwise the model is
loaded here. Reports through callbacks; never prints.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from schemas.config import ModalinkConfig
from schemas.errors import ConfigError
from stages.localize.centring import CentringChoice
from stages.localize.window import WindowChoice


@dataclass(frozen=True)
class LocalizePaths:
    """What the stage reads and writes."""

    logs: tuple[Path, ...]  # drive logs (MCAP, bag, ROS 2 bag folder, KITTI folder), in output order
    map_version: Path  # one map version folder, e.g. ws/maps/city/v0003
    model: Path  # the encoder's model.pt (the one the map was built with)
    out: Path  # poses.parquet to write


@dataclass
class LogSummary:
    """One log's part of the output."""

    log: Path
    drive: str
    queries: int
    protocol: str  # "revisit" / "same-traversal" / "" (no ground truth)
    median_error_m: float | None  # where the log has ground-truth poses
    window: WindowChoice | None  # the smoother's window (None: each image alone)
    prior_used: int  # queries the GNSS prior was used for
    warnings: list[str] = field(default_factory=list)
    centring: CentringChoice | None = None  # whether the drive was searched centred by its own mean


@dataclass
class LocalizeResult:
    """What ``localize`` wrote."""

    out: Path
    rows: int
    logs: list[LogSummary]


def localize(cfg: ModalinkConfig, paths: LocalizePaths, encoder: Any | None = None, check_preset: bool = False,
             on_map: Callable[[Any], None] | None = None,
             on_log_start: Callable[[Path], Callable[[int], None] | None] | None = None,
             on_log_done: Callable[[LogSummary], None] | None = None) -> LocalizeResult:
    """Localize ``paths.logs`` against ``paths.map_version`` and write ``paths.out``.

    Args:
        encoder: anything with the encoder API (``encode_rgb``; optionally pooled ``map``); default: the
            model at ``paths.model`` loaded in this process.
        check_preset: refuse a map built with another preset than ``cfg.preset`` (the map's own FoV
            settings are used either way).
        on_map: called with the opened map (``stages.index.loaded.LoadedMap``) before any log is read.
        on_log_start: called with each log before it is read; may return a progress callback
            ``(n_images)`` for that log.
        on_log_done: called with each log's summary (its warnings included) as soon as it is localized.
    """
    from stages.encoder.api import load_encoder
    from stages.index.loaded import open_map
    from stages.localize.poses_io import write_poses
    from stages.localize.prior import prior_params
    from stages.localize.run import build_poses_table, check_compatible, concat_columns, localize_log
    from stages.localize.window import sequence_params
    from stages.sources.open import drive_id_for

    # each log is one drive of the poses file, named by its file: two logs of one name would be merged
    by_id: dict[str, list[str]] = {}
    for log in paths.logs:
        by_id.setdefault(drive_id_for(Path(log)), []).append(str(log))
    dupes = {d: logs for d, logs in by_id.items() if len(logs) > 1}
    if dupes:
        d, logs = next(iter(sorted(dupes.items())))
        raise ConfigError(f"several logs map to drive id {d} ({', '.join(logs)}); their rows would be one drive: "
                          "localize them in separate calls (--out each its own file)")
    lc = cfg.localize
    lmap = open_map(Path(paths.map_version))
    encoder = encoder if encoder is not None else load_encoder(Path(paths.model))
    check_compatible(lmap, encoder, cfg.preset if check_preset else None)
    if on_map:
        on_map(lmap)
    seq = sequence_params(lc, lc.sequence_window, lc.sequence_mode)
    spacing = lc.keyframes_m if lc.every == 1 else 0.0
    parts, windows, centred, summaries = [], {}, {}, []
    for log in paths.logs:
        progress = on_log_start(Path(log)) if on_log_start else None
        chosen: list[WindowChoice] = []
        centrings: list[CentringChoice] = []
        cols, warnings = localize_log(Path(log), lmap, encoder, source=cfg.source, fov=cfg.fov, every=lc.every,
                                      keyframes_m=spacing, top_k=lc.top_k, batch_size=lc.batch_size, sequence=seq,
                                      prior=lc.prior, prior_params=prior_params(lc), on_progress=progress,
                                      on_window=chosen.append, centring=lc.drive_centring,
                                      centring_min_s=lc.drive_centring_min_s, on_centring=centrings.append,
                                      margin_radius_m=lc.margin_radius_m)
        errs = sorted(e for e in cols["error_m"] if e is not None)
        summary = LogSummary(Path(log), cols["drive"][0] if cols["drive"] else "", len(cols["stamp_ns"]),
                             cols["protocol"][0] if cols["protocol"] else "",
                             errs[len(errs) // 2] if errs else None, chosen[0] if chosen else None,
                             sum(1 for u in cols.get("prior_used", []) if u), list(warnings),
                             centrings[0] if centrings else None)
        if summary.window is not None and summary.drive:
            windows[summary.drive] = summary.window.frames
        if summary.centring is not None and summary.drive:
            centred[summary.drive] = summary.centring.centred
        summaries.append(summary)
        parts.append(cols)
        if on_log_done:
            on_log_done(summary)
    table = build_poses_table(concat_columns(parts), lmap, lc.top_k, max(lc.sequence_window, 0),
                              lc.sequence_mode if seq else "", sequence_windows=windows or None,
                              centred_drives=centred or None)
    write_poses(table, Path(paths.out))
    return LocalizeResult(Path(paths.out), table.num_rows, summaries)
