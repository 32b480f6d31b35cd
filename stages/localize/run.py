"""Localize a new drive's camera images against a map: crop like the shards, encode, search.

Only camera images are read (``need_lidar=False``). The FoV crop is the one ingest applied to the
map's keyframes, taken from the map's manifest (its shards' FovConfig), computed from the query
drive's *own* CameraInfo: the crop window follows the query camera's intrinsics. Its elevation limit
is measured in the LiDAR's frame when the log has a LiDAR->camera extrinsic, else in the vehicle body's
frame from the camera's mounting (see ``crop_reference``), else level with the camera.

Ground truth: when the query drive has poses whose world frame is the map's, each query gets its
interpolated ``T_world_cam`` and the error of the estimate; otherwise those columns are null.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import partial
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy.spatial import cKDTree

from schemas.config import FovConfig, LocalizeConfig, SourceConfig
from schemas.errors import CalibrationError, ConfigError, InputError
from schemas.poses import GT_COLS, IMAGE_COLS, POSE_COLS, PROTOCOL_REVISIT, PROTOCOL_SAME
from schemas.recall import one_percent_n
from stages.encoder.api import encode_batches
from stages.index.geometry import pose_columns
from stages.index.loaded import LoadedMap
from stages.localize.heading import heading_columns
from stages.localize.poses_io import poses_table
from stages.localize.prior import PriorParams, columns_with_prior, gated_index, plan_prior
from stages.localize.centring import CentringChoice, choose_centring, descriptor_buffer, drive_mean
from stages.localize.links import with_links
from stages.localize.margin import match_margins
from stages.localize.sequence import SequenceParams, filter_matches, map_chains
from stages.localize.window import DERIVED, WindowChoice, derived_window
from stages.poses.camera_track import camera_poses, camera_stamps_ns, spaced_frames



MARGIN_RADIUS_M = LocalizeConfig().margin_radius_m


@dataclass
class QueryPlan:
    """Which camera frames of a drive are queries, and their ground truth where known."""

    drive: str
    cam_idx: np.ndarray  # indices into DriveIndex.camera
    stamps_ns: np.ndarray
    T_world_cam_gt: np.ndarray | None  # (Q, 4, 4) or None; rows of NaN where the trajectory does not cover
    warnings: list[str] = field(default_factory=list)


def check_compatible(lmap: LoadedMap, encoder: Any, preset: str | None = None) -> None:
    """Refuse an encoder or preset the map was not built with.

    Raises:
        ConfigError: the model checksum, descriptor dimension, model config or preset differ.
    """
    m = lmap.manifest
    ref = f"map {m.name} {m.version}"
    if encoder.checksum != m.model_checksum:
        raise ConfigError(
            f"{ref} was built with model {m.model_name!r} (sha256 {m.model_checksum[:12]}), but the given model is "
            f"sha256 {encoder.checksum[:12]}; pass that model with --model or rebuild the map with `modalink build-map`")
    if int(encoder.descriptor_dim) != int(m.descriptor_dim):
        raise ConfigError(f"{ref} holds {m.descriptor_dim}-D descriptors, the model makes {encoder.descriptor_dim}-D; rebuild the map")
    if preset is not None and m.preset and preset != m.preset:
        raise ConfigError(f"{ref} was built with the {m.preset!r} preset, not {preset!r}; drop --preset or rebuild the map")


def fov_config_of(lmap: LoadedMap, fallback: FovConfig) -> FovConfig:
    """The FovConfig recorded in the map (unknown keys ignored), else ``fallback``."""
    rec = lmap.manifest.fov or {}
    known = {f.name for f in fields(FovConfig)}
    try:
        return FovConfig(**{k: v for k, v in rec.items() if k in known}) if rec else fallback
    except TypeError:
        return fallback


def plan_queries(index, lmap: LoadedMap, every: int = 1, keyframes_m: float = 0.0) -> QueryPlan:
    """Pick query frames (every Nth, or one per ``keyframes_m`` of travel) and attach ground truth."""
    where = str(index.log_path)
    stamps = camera_stamps_ns(index)
    if every < 1:
        raise ConfigError(f"--every must be >= 1, got {every}")
    warnings: list[str] = []
    T_gt = None
    if index.poses is not None:
        covered, T_gt = camera_poses(index, stamps)
    if keyframes_m > 0:
        if T_gt is None:
            raise InputError(f"{where}: --keyframes {keyframes_m:g}m needs the drive's poses, and it has none; use --every N")
        idx_cov = np.flatnonzero(covered)
        sel = idx_cov[spaced_frames(T_gt[idx_cov], keyframes_m)[0]]
    else:
        sel = np.arange(0, len(stamps), every)
    if T_gt is not None and index.poses.world_frame != lmap.manifest.world_frame:
        warnings.append(f"{where}: poses are in frame {index.poses.world_frame!r}, the map in {lmap.manifest.world_frame!r}; "
                        "no ground truth, errors left empty")
        T_gt = None
    return QueryPlan(drive=index.drive_id, cam_idx=sel, stamps_ns=stamps[sel],
                     T_world_cam_gt=None if T_gt is None else T_gt[sel], warnings=warnings)


def crop_reference(index) -> np.ndarray | None:
    """The frame whose horizontal plane the FoV crop's elevation limit is measured in, as ``T_cam_ref``.

    The map's crop cut the rows above the LiDAR's top beam, in the LiDAR's frame. A query log read
    without LiDAR has no LiDAR frame, so the crop is measured against the vehicle body (``T_body_cam``
    from the log's static transforms): vehicle LiDARs are mounted level with the body (KITTI, the
    simulator). Only when neither is known does the crop assume a LiDAR level with the camera; a camera
    pitched down 1 deg then shifts the window by ~6 px at fy 360, which halved recall@1 on the demo.
    """
    if index.T_cam_lidar is not None:
        return index.T_cam_lidar
    if getattr(index, "T_body_cam", None) is not None:
        return np.linalg.inv(np.asarray(index.T_body_cam, np.float64))
    return None


def stored_k(top_k: int, map_keyframes: int, map_rows: int | None = None) -> int:
    """How many matches a row keeps: the asked top-k, at least 10 and recall@1 %'s N, at most the map's rows."""
    rows = map_keyframes if map_rows is None else map_rows
    return int(min(rows, max(top_k, 10, one_percent_n(map_keyframes))))


def map_places(lmap: LoadedMap) -> int:
    """Distinct keyframes (drive, keyframe index) of a map: its rows counted once per place, not per view.

    recall@1 %'s N is 1 % of the places: a two-view map does not get a twice as lenient N.
    """
    if len(lmap.drive) == 0:
        return 0
    _, drive_rank = np.unique(np.asarray(lmap.drive).astype(str), return_inverse=True)
    key = drive_rank.ravel().astype(np.int64) * (int(np.max(lmap.keyframe_index)) + 1) + lmap.keyframe_index
    return int(len(np.unique(key)))


def localize_log(
    log_path: Path,
    lmap: LoadedMap,
    encoder: Any,
    *,
    source: SourceConfig | None = None,
    fov: FovConfig | None = None,
    every: int = 1,
    keyframes_m: float = 0.0,
    top_k: int = 10,
    batch_size: int = 16,
    sequence: SequenceParams | None = None,
    on_total: Callable[[int], None] | None = None,
    on_progress: Callable[[int], None] | None = None,
    prior: str = "none",
    prior_params: PriorParams | None = None,
    on_window: Callable[[WindowChoice], None] | None = None,
    centring: bool = True,
    centring_min_s: float = 60.0,
    on_centring: Callable[[CentringChoice], None] | None = None,
    search_batch: int = 1024,
    margin_radius_m: float = MARGIN_RADIUS_M,
) -> tuple[dict[str, list], list[str]]:
    """Localize one drive log's camera images; returns poses columns (see schemas/poses.py) and warnings.

    ``sequence.window`` -1 is derived from this drive's query rate (``on_window`` hears the choice).
    With ``centring`` a drive whose queries span at least ``centring_min_s`` seconds and no GNSS prior is
    searched centred by its own mean (stages/localize/centring.py; ``on_centring`` hears the choice): its
    images are all encoded before any is searched. Other drives are searched batch by batch as encoded.
    ``margin_radius_m``: the ``margin`` columns' radius (stages/localize/margin.py).
    """
    from stages.sources.open import open_log

    fov = fov_config_of(lmap, fov or FovConfig())
    with open_log(Path(log_path)) as log:
        index = log.index(source or SourceConfig(), need_lidar=False)
        if index.camera_calibration is None:
            raise CalibrationError(f"{log_path}: no camera intrinsics (CameraInfo or KITTI calib_cam_to_cam.txt); "
                                   "localize needs them for the FoV crop")
        plan = plan_queries(index, lmap, every, keyframes_m)
        # what the reader dropped or doubted (GNSS fixes not used, duplicated frames, ...): said as ingest says it
        plan.warnings[:0] = list(index.warnings)
        if index.skipped:
            plan.warnings.insert(len(index.warnings), f"{Path(log_path).name}: skipped while reading: " + ", ".join(
                f"{k} {v}" for k, v in sorted(index.skipped.items())))
        prior_params = prior_params or PriorParams()
        qprior, prior_warnings = plan_prior(index, plan.stamps_ns, lmap, prior, prior_params)
        plan.warnings.extend(prior_warnings)
        sequence = resolve_window(sequence, plan, lmap, on_window)
        choice = choose_centring(plan.stamps_ns, lmap, centring, centring_min_s, gnss_prior=qprior is not None)
        if on_centring is not None:
            on_centring(choice)
        if on_total is not None:
            on_total(len(plan.cam_idx))
        k = stored_k(top_k, map_places(lmap), lmap.manifest.keyframe_count)
        # the sequence filter weighs deeper per-image lists than the stored top-k
        k_search = min(lmap.manifest.keyframe_count, max(k, sequence.search_k)) if sequence and sequence.window > 0 else k
        refs = [index.camera[i] for i in plan.cam_idx]
        crops = query_crops(log, refs, index.camera_calibration, crop_reference(index), fov, batch_size)
        # pipelined over the executor's workers when the encoder is pooled (same bits per batch)
        encoded = _counted(encode_batches(encoder, "rgb", crops), on_progress)
        if choice.centred:  # the drive's mean first: every image encoded, then searched
            with descriptor_buffer(len(refs), int(encoder.descriptor_dim)) as desc:
                done = 0
                for d in encoded:
                    if done + len(d) > len(desc):
                        raise InputError(f"{log_path}: more camera images than the {len(desc)} planned queries; the log changed while read")
                    desc[done:done + len(d)] = d
                    done += len(d)
                mean = drive_mean(desc[:done])
                scores, ids, gated = search_drive(lmap, (desc[s:s + search_batch] for s in range(0, done, search_batch)),
                                                  k_search, qprior, mean)
        else:  # each batch searched as it is encoded
            scores, ids, gated = search_drive(lmap, encoded, k_search, qprior)
    if len(ids) != len(plan.cam_idx):
        raise InputError(f"{log_path}: read {len(ids)} of {len(plan.cam_idx)} query images; the log is truncated")
    columns = partial(result_columns, margin_radius_m=margin_radius_m)
    return columns_with_prior(plan, lmap, scores, ids, gated, qprior, prior_params, sequence, k, columns), plan.warnings


def _counted(encoded, on_progress: Callable[[int], None] | None):
    """The descriptor batches of ``encode_batches``, reporting each batch's size to ``on_progress``."""
    for n, d in encoded:
        if on_progress is not None:
            on_progress(n)
        yield d


def search_drive(lmap: LoadedMap, batches, k: int, qprior=None, mean: np.ndarray | None = None):
    """(scores, ids, gated or None) of one drive's query descriptors, given as consecutive (n, D) batches:
    the map's top-``k`` of each, and with a GNSS prior the top-``k`` inside each query's gate. With
    ``mean`` (the drive's mean descriptor) both searches are centred by it (stages/index/centred.py)."""
    from stages.index.centred import CentredIndex

    centred = mean is not None
    gate = gated_index(lmap, centred) if qprior is not None else None
    scores_all, ids_all, gated_all = [], [], []
    done = 0
    for b in batches:
        q = CentredIndex.queries(b, mean) if centred else np.asarray(b, np.float32)
        s, i = lmap.search(q, k, centred=centred)
        scores_all.append(s)
        ids_all.append(i)
        if gate is not None:  # the same images, searched again inside each one's GNSS gate
            rows = np.arange(done, done + len(q))
            radii = np.where(qprior.usable[rows], qprior.radius_m[rows], np.nan)
            gated_all.append(gate.search(q, qprior.xyz[rows], radii, k))
        done += len(q)
    scores = np.concatenate(scores_all) if scores_all else np.zeros((0, k), np.float32)
    ids = np.concatenate(ids_all) if ids_all else np.zeros((0, k), np.int64)
    gated = (np.concatenate([g[0] for g in gated_all]), np.concatenate([g[1] for g in gated_all])) if gated_all else None
    return scores, ids, gated


def query_crops(log, refs: list, calib, T_cam_ref: np.ndarray | None, fov: FovConfig, batch_size: int):
    """``(n, (n, h, w, 3) uint8)`` batches of the camera images ``refs`` (rectified as ``calib`` says), cut
    to the map's FoV crop."""
    from stages.fov.transform import crop_camera_image
    from stages.sources.rectify import rectified_images

    K = np.asarray(calib.K, dtype=np.float64)
    batch: list[np.ndarray] = []
    for _ref, rgb in rectified_images(log.read_images(refs), calib):
        batch.append(crop_camera_image(rgb, K, T_cam_ref, fov)[0])
        if len(batch) >= batch_size:
            yield len(batch), np.stack(batch)
            batch = []
    if batch:
        yield len(batch), np.stack(batch)


def resolve_window(sequence: SequenceParams | None, plan: QueryPlan, lmap: LoadedMap,
                   on_window: Callable[[WindowChoice], None] | None = None) -> SequenceParams | None:
    """``sequence`` for this drive: window -1 derived from its query rate (stages/localize/window.py), 0 None.

    ``on_window`` hears the window used (and, when derived, the rate and spacing it came from).
    """
    from dataclasses import replace

    if sequence is None or sequence.window == 0:
        return None
    if sequence.window > 0:
        choice = WindowChoice(frames=sequence.window)
    elif sequence.window == DERIVED:
        spacing = map_chains(lmap.drive, lmap.keyframe_index, lmap.positions, gap=0,
                             view_yaw_deg=lmap.view_yaw_deg).spacing_m
        choice = derived_window(plan.stamps_ns, spacing, sequence.window_keyframes, sequence.typical_speed_mps)
        sequence = replace(sequence, window=choice.frames)
    else:
        raise ConfigError(f"sequence window {sequence.window}: give -1 (derived from the frame rate) or >= 0 frames")
    if on_window is not None:
        on_window(choice)
    return sequence


def empty_view_rows(lmap: LoadedMap, max_empty: float) -> np.ndarray:
    """(N,) bool: rows of a (drive, view) whose depth images are on average at least ``max_empty`` empty.

    A LiDAR that does not see 360 deg leaves some views (nearly) empty: their descriptors are alike at
    every keyframe, so as evidence they would hold the smoother still on one of them. From the manifest's
    ``view_empty_fraction``; maps without it (1.x) have none.
    """
    frac = lmap.manifest.view_empty_fraction or {}
    out = np.zeros(len(lmap.drive), bool)
    for drive, views in frac.items():
        for yaw, share in views.items():
            try:
                yaw_deg, share = float(yaw), float(share)
            except (TypeError, ValueError):
                continue  # an unreadable entry: the view stays evidence, as in a map without the figures
            if share >= max_empty:
                out |= (lmap.drive == drive) & np.isclose(lmap.view_yaw_deg, yaw_deg)
    return out


def sequence_filter(plan: QueryPlan, lmap: LoadedMap, scores: np.ndarray, ids: np.ndarray,
                    params: SequenceParams) -> tuple[np.ndarray, np.ndarray]:
    """The sequence filter's (scores, ids) for one drive's per-image search results (same shapes)."""
    band_gap = params.max_band + 1  # drives never touch: a band cannot reach across the gap
    chains = map_chains(lmap.drive, lmap.keyframe_index, lmap.positions, gap=band_gap, view_yaw_deg=lmap.view_yaw_deg,
                        substeps=params.substeps)
    chains = with_links(chains, lmap.positions, lmap.pose[:, 3:7], params.link_radius_keyframes, params.link_max_angle_deg)
    empty = empty_view_rows(lmap, params.max_view_empty)
    evidence_ids = np.where((ids >= 0) & ~empty[np.maximum(ids, 0)], ids, -1) if empty.any() else ids
    f_ids, f_scores = filter_matches(evidence_ids, scores, plan.stamps_ns, chains, params, k=ids.shape[1])
    return f_scores, f_ids


def result_columns(plan: QueryPlan, lmap: LoadedMap, scores: np.ndarray, ids: np.ndarray,
                   sequence: SequenceParams | None = None, keep: int | None = None,
                   margin_radius_m: float = MARGIN_RADIUS_M) -> dict[str, list]:
    """Poses columns from search results (pure: arrays in, columns out).

    With ``sequence`` (window > 0) the estimate and ``topk_*`` come from the sequence filter and the
    ``image_*`` columns keep the per-image results; otherwise ``image_*`` are null. ``keep``: ranked
    matches stored per row (default: all given). ``margin`` / ``image_margin`` are taken over the whole
    lists given (deeper than ``keep``), rivals more than ``margin_radius_m`` from the best match.
    """
    q = len(ids)
    image = None
    image_margin = None
    if sequence is not None and sequence.window > 0 and q:
        image = (scores[:, :keep], ids[:, :keep])
        image_margin = match_margins(lmap.positions, scores, ids, margin_radius_m)
        scores, ids = sequence_filter(plan, lmap, scores, ids, sequence)
    margin = match_margins(lmap.positions, scores, ids, margin_radius_m)
    scores, ids = scores[:, :keep], ids[:, :keep]
    best = ids[:, 0] if q else np.zeros(0, np.int64)
    est = lmap.pose[best] if q else np.zeros((0, 7))
    protocol = PROTOCOL_SAME if plan.drive in set(lmap.manifest.drives) else PROTOCOL_REVISIT
    cols: dict[str, Any] = {
        "stamp_ns": plan.stamps_ns.astype(np.int64), "query_index": np.arange(q, dtype=np.int32),
        "frame_index": plan.cam_idx.astype(np.int32), "drive": [plan.drive] * q,
        **{c: est[:, j] for j, c in enumerate(POSE_COLS)},
        "match_id": best.astype(np.int64), "match_drive": [str(v) for v in lmap.drive[best]],
        "match_keyframe_index": lmap.keyframe_index[best].astype(np.int32),
        "score": scores[:, 0].astype(np.float32) if q else np.zeros(0, np.float32),
        "distance": np.sqrt(np.maximum(0.0, 2.0 - 2.0 * scores[:, 0])).astype(np.float32) if q else np.zeros(0, np.float32),
        "topk_ids": [list(map(int, r)) for r in ids], "topk_scores": [list(map(float, r)) for r in scores],
        "topk_x": [list(lmap.pose[r, 0]) for r in ids], "topk_y": [list(lmap.pose[r, 1]) for r in ids],
        "topk_z": [list(lmap.pose[r, 2]) for r in ids],
        "map_name": [lmap.manifest.name] * q, "map_version": [lmap.manifest.version] * q, "protocol": [protocol] * q,
    }
    if plan.T_world_cam_gt is not None and q:
        T = plan.T_world_cam_gt
        ok = np.isfinite(T).all(axis=(1, 2))
        gt = np.full((q, 7), np.nan)
        if ok.any():
            g = pose_columns(T[ok])
            gt[ok] = np.stack([g[c] for c in POSE_COLS], axis=1)
        err = np.linalg.norm(est[:, :3] - gt[:, :3], axis=1)
        nearest, _ = cKDTree(lmap.positions).query(np.where(ok[:, None], gt[:, :3], 0.0))
        nearest = np.where(ok, nearest, np.nan)
        for j, c in enumerate(GT_COLS):
            cols[c] = _nullable(gt[:, j])
        cols["error_m"] = _nullable(err)
        cols["gt_nearest_map_m"] = _nullable(nearest)
    else:
        gt = None
        for c in (*GT_COLS, "error_m", "gt_nearest_map_m"):
            cols[c] = [None] * q
    cols.update(_image_columns(lmap, image, gt, q))
    cols["margin"] = _nullable(margin)
    cols["image_margin"] = [None] * q if image_margin is None else _nullable(image_margin)
    cols.update(heading_columns(lmap.pose, lmap.view_yaw_deg, best, gt, None if image is None else image[1][:, 0]))
    return cols


def _image_columns(lmap: LoadedMap, image: tuple[np.ndarray, np.ndarray] | None, gt: np.ndarray | None,
                   q: int) -> dict[str, list]:
    """The per-image match columns (null when the estimate is the image's own match)."""
    if image is None:
        return {c: [None] * q for c in IMAGE_COLS}
    scores, ids = image
    best = ids[:, 0]
    err = np.linalg.norm(lmap.pose[best, :3] - gt[:, :3], axis=1) if gt is not None else np.full(q, np.nan)
    return {
        "image_match_id": best.astype(np.int64).tolist(), "image_score": scores[:, 0].astype(np.float32).tolist(),
        "image_topk_ids": [list(map(int, r)) for r in ids],
        "image_topk_x": [list(lmap.pose[r, 0]) for r in ids], "image_topk_y": [list(lmap.pose[r, 1]) for r in ids],
        "image_topk_z": [list(lmap.pose[r, 2]) for r in ids], "image_error_m": _nullable(err),
    }


def _nullable(a: np.ndarray) -> list:
    return [None if not np.isfinite(v) else float(v) for v in a]


def concat_columns(parts: list[dict[str, list]]) -> dict[str, list]:
    """Concatenate several drives' columns (for `localize LOG...`)."""
    out: dict[str, list] = {}
    for p in parts:
        for k, v in p.items():
            out.setdefault(k, []).extend(list(v))
    return out


def build_poses_table(columns: dict[str, list], lmap: LoadedMap, top_k: int, sequence_window: int = 0,
                      sequence_mode: str = "", sequence_windows: dict[str, int] | None = None,
                      centred_drives: dict[str, bool] | None = None):
    """The poses table with file metadata (map name, version, keyframes, asked top-k, sequence window and mode).

    ``sequence_windows``: the window each drive used (derived ones differ with the frame rate); the
    ``sequence_window`` entry is then the largest of them. ``centred_drives``: per drive, whether it was
    searched centred by its own mean (its scores are then cosines of centred descriptors).
    """
    import json

    m = lmap.manifest
    # map_keyframes: places (recall@1 %'s M); map_rows: index rows, one per (keyframe, view)
    meta = {"map_name": m.name, "map_version": m.version, "map_keyframes": map_places(lmap), "map_rows": m.keyframe_count,
            "top_k": top_k,
            "sequence_window": max(sequence_windows.values()) if sequence_windows else sequence_window,
            "sequence_mode": sequence_mode}
    if sequence_windows:
        meta["sequence_windows"] = json.dumps(sequence_windows, sort_keys=True)
    if centred_drives:
        meta["centred_drives"] = json.dumps(centred_drives, sort_keys=True)
    return poses_table(columns, meta)
