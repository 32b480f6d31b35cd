"""Ingest: one drive log -> keyframe shards (``<shards>/<drive_id>/part-NNNNN.parquet`` + manifest.json).

Flow (the design's data flow): build the reader's light index (stamps, poses, calibration) -> pair camera
and LiDAR by nearest stamp -> camera poses on the interpolated trajectory -> keyframes every
``spacing_m`` of travel, chosen from poses alone -> decode only the keyframes' image and cloud -> FoV
transform -> shard sink. The shard-set manifest is written last: a drive folder without it is not a
complete shard set, and readers ignore it.

Re-ingest keeps the old set: the new set is written in ``<shards>/.staging/<drive>/`` and swapped in
atomically only when complete (see :mod:`stages.ingest.swap`), so a failure or a kill leaves the old set
exactly as it was.

Resume and no-op: parts hold a fixed number of keyframes and are written atomically, so an interrupted run
keeps its finished parts; a ``.progress.json`` beside them records the input fingerprint and config they
were made with. A rerun with the same fingerprint and config skips finished parts, or the whole drive when
its set is complete and its parts match the manifest (verified, sha256 included), so a finished rerun
changes no byte. The fingerprint holds the shard contract version and the shard code version, so a set
made by other code is re-made, and the result says why.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from schemas.config import ModalinkConfig
from schemas.errors import CalibrationError, InputError
from schemas.shard import ROWS_PER_PART, SHARD_CONTRACT, SHARD_SET_CONTRACT, KeyframeRecord, scan_unit_for
from schemas.versioning import seal
from stages.fov.transform import fov_transform
from stages.ingest.fingerprint import log_fingerprint
from stages.ingest.gnss_track import gnss_track
from stages.ingest.prefetch import Prefetch
from stages.ingest.set_state import MANIFEST, PROGRESS, inputs_key, resumable_parts, set_state
from stages.ingest.swap import drive_lock, recover_interrupted_swap, staging_dir, swap_in
from stages.io.atomic import sha256_file, write_json_atomic
from stages.io.in_order import in_order
from stages.poses.camera_track import camera_poses, camera_stamps_ns, spaced_frames
from stages.poses.sync import pair_nearest
from stages.shards.verify import describe_parts
from stages.shards.writer import ShardSink, record_to_row
from stages.sources.open import open_log
from stages.sources.records import DriveIndex, PlannedStampMismatch
from stages.sources.rectify import rectified_images


@dataclass
class KeyframePlan:
    """Which frames become keyframes, decided from poses alone (nothing heavy decoded yet)."""

    cam_idx: np.ndarray  # indices into index.camera of the keyframes
    lidar_idx: np.ndarray  # indices into index.lidar, paired with cam_idx
    T_world_cam: np.ndarray  # (K, 4, 4)
    travelled_m: np.ndarray  # (K,) travelled distance at each keyframe
    drive_length_m: float
    counts: dict[str, int] = field(default_factory=dict)


@dataclass
class IngestResult:
    """What one ingest did: counts for the summary line and the manifest path."""

    drive_id: str
    shard_dir: Path
    keyframes: int
    skipped: dict[str, int]
    bytes_read: int
    wall_s: float
    up_to_date: bool = False
    warnings: list[str] = field(default_factory=list)
    manifest: dict = field(default_factory=dict)
    remade_reason: str = ""  # why an existing shard set was replaced ("" when there was none)


def plan_keyframes(index: DriveIndex, cfg: ModalinkConfig) -> KeyframePlan:
    """Pair camera/LiDAR, put camera frames on the trajectory and pick keyframes every spacing_m."""
    where = str(index.log_path)
    cam_ns = camera_stamps_ns(index)
    if not index.lidar:
        raise InputError(f"{where}: no LiDAR point clouds found; check `modalink inspect {where}` or pass --lidar-topic")
    if index.poses is None:
        raise InputError(f"{where}: no poses (Odometry, PoseStamped, TF or NavSatFix); record a pose source or pass --pose-topic")
    if index.T_cam_lidar is None:
        raise CalibrationError(f"{where}: no LiDAR->camera extrinsic (TF or KITTI calib); add /tf_static or calib files")
    if index.camera_calibration is None:
        raise CalibrationError(f"{where}: no camera intrinsics (CameraInfo or KITTI calib_cam_to_cam.txt)")

    lidar_ns = np.array([r.stamp_ns for r in index.lidar], dtype=np.int64)
    tol_ns = int(round(cfg.source.sync_tolerance_ms * 1e6))
    cam_idx, lidar_idx = pair_nearest(cam_ns, lidar_ns, tol_ns)
    counts = {"camera_frames": len(cam_ns), "lidar_scans": len(lidar_ns), "unpaired_camera": len(cam_ns) - len(cam_idx)}

    covered, T_world_cam_all = camera_poses(index, cam_ns[cam_idx])
    counts["outside_poses"] = int((~covered).sum())
    cam_idx, lidar_idx, T_world_cam_all = cam_idx[covered], lidar_idx[covered], T_world_cam_all[covered]
    if len(cam_idx) == 0:
        raise InputError(
            f"{where}: no camera frame has a LiDAR scan within {cfg.source.sync_tolerance_ms:g} ms and a pose; "
            f"check the clocks or raise --set source.sync_tolerance_ms"
        )
    kf, travelled = spaced_frames(T_world_cam_all, cfg.keyframes.spacing_m)
    length = float(travelled[-1])
    if length < cfg.keyframes.spacing_m:
        raise InputError(
            f"{where}: the drive is only {length:.1f} m long, shorter than the {cfg.keyframes.spacing_m:g} m keyframe spacing; "
            f"give a longer drive or lower --set keyframes.spacing_m"
        )
    counts["paired_frames"] = len(cam_idx)
    counts["keyframes_planned"] = len(kf)
    return KeyframePlan(cam_idx[kf], lidar_idx[kf], T_world_cam_all[kf], travelled[kf], length, counts)


def ingest_log(
    log_path: Path,
    shard_dir: Path,
    cfg: ModalinkConfig,
    drive_id: str,
    on_plan: Callable[[int], None] | None = None,
    on_keyframe: Callable[[], None] | None = None,
    rows_per_part: int = ROWS_PER_PART,
    verify_existing: bool = True,
) -> IngestResult:
    """Ingest one drive log into ``shard_dir``; resumes an interrupted run, no-op when up to date.

    An existing set of the drive stays in place, byte for byte, until the new one is complete.
    ``verify_existing=False`` trusts a matching manifest without checking the parts (for a set whose
    parts live elsewhere, e.g. behind a storage URI).
    """
    t0 = time.perf_counter()
    log_path = Path(log_path)
    shard_dir = Path(shard_dir)
    key = inputs_key(log_fingerprint(log_path), cfg, drive_id)
    with drive_lock(shard_dir):
        recover_interrupted_swap(shard_dir)
        reason, manifest = set_state(shard_dir, key, verify_existing)
        if reason is None:
            return IngestResult(drive_id, shard_dir, manifest["counts"]["keyframes"], manifest["skipped"], 0,
                                time.perf_counter() - t0, up_to_date=True, manifest=manifest)
        staged = staging_dir(shard_dir)
        missed_swap, staged_manifest = set_state(staged, key, True)
        if missed_swap is None:  # complete already: a previous run died just before its swap
            res = IngestResult(drive_id, shard_dir, staged_manifest["counts"]["keyframes"],
                               staged_manifest["skipped"], 0, 0.0, manifest=staged_manifest)
        else:
            res = _write_shard_set(log_path, staged, cfg, drive_id, key, on_plan, on_keyframe, rows_per_part)
        swap_in(staged, shard_dir)
    res.shard_dir, res.remade_reason, res.wall_s = shard_dir, reason, time.perf_counter() - t0
    return res


def _write_shard_set(log_path: Path, shard_dir: Path, cfg: ModalinkConfig, drive_id: str, key: dict,
                     on_plan: Callable[[int], None] | None, on_keyframe: Callable[[], None] | None,
                     rows_per_part: int) -> IngestResult:
    """Write (or resume) the complete shard set of ``log_path`` in ``shard_dir``, manifest last.

    Planning stamps the images and clouds of unread compressed chunks from their log times; reading a
    keyframe confirms its header stamp. Where one disagrees (the log-time-to-stamp offset drifts inside
    the log) the log is planned again from every message header, so the shards are those a full read
    gives; what the first plan wrote is discarded.
    """
    try:
        return _write_planned(log_path, shard_dir, cfg, drive_id, key, on_plan, on_keyframe, rows_per_part, key)
    except PlannedStampMismatch as exc:
        if cfg.source.heavy_stamps == "header":
            raise
        first = str(exc)
    header_cfg = replace(cfg, source=replace(cfg.source, heavy_stamps="header"))
    # Resume state of the header plan is its own: a run killed during it never continues the first plan's parts.
    res = _write_planned(log_path, shard_dir, header_cfg, drive_id, key, on_plan, on_keyframe, rows_per_part,
                         {**key, "heavy_stamps": "header"})
    res.warnings.append(f"planned again from the message headers (every image and cloud chunk decompressed): {first}")
    return res


class _Parts:
    """The shard parts of one plan, flushed every ``rows_per_part`` rows and each flush recorded for resume."""

    def __init__(self, shard_dir: Path, progress: dict, rows_per_part: int):
        done = progress["parts"]
        self.shard_dir, self.progress, self.rows_per_part = shard_dir, progress, rows_per_part
        self.written = len(done) * rows_per_part
        self.empty_clouds = done[-1]["empty_clouds"] if done else 0  # cumulative at each flush
        # Parts are flushed here (not by the sink) so each flush can be recorded for resume.
        self.sink = ShardSink(shard_dir, rows_per_part=1 << 30, first_part=len(done))

    def add(self, k: int, row: dict | None) -> None:
        """Plan position ``k``'s row, or None: its scan was empty (skipped and counted)."""
        if row is None:
            self.empty_clouds += 1
            return
        self.sink.add_row(row)
        self.written += 1
        if self.sink.rows_in_part >= self.rows_per_part:
            self.sink.flush()
            # its sha256: a resume keeps the part only if it still has these bytes (not damaged meanwhile)
            self.progress["parts"].append({"plan_end": k + 1, "empty_clouds": self.empty_clouds,
                                           "sha256": sha256_file(self.sink.paths[-1])})
            write_json_atomic(self.shard_dir / PROGRESS, self.progress)


def _keyframe_rows(frames, start: int, plan, index, cfg: ModalinkConfig, drive_id: str, log_path: Path,
                   first_row: int, on_keyframe: Callable[[], None] | None):
    """(plan position, shard row or None for an empty scan) of each keyframe, in plan order.

    Reading runs in log order (on the prefetch thread where the reader allows); the FoV transform and PNG
    encoding of each keyframe run on a small thread pool (numpy and cv2 release the GIL), at most 2 per
    worker in flight so memory stays bounded. Rows come out in order, so the output bytes do not depend on
    timing; a read error or an interrupt first hands out the rows already transformed (kept for resume).
    """
    calib = index.camera_calibration
    rows = {"next": first_row}  # keyframe_index of the next non-empty keyframe

    def inputs():
        for k, ((cam_ref, rgb), (lidar_ref, xyz)) in enumerate(frames, start=start):
            if on_keyframe:
                on_keyframe()
            yield k, cam_ref, rgb, lidar_ref, xyz

    with ThreadPoolExecutor(max_workers=_workers()) as pool:
        def submit(item):
            k, cam_ref, rgb, lidar_ref, xyz = item
            if xyz.shape[0] == 0:  # an empty or all-NaN scan cannot make a depth image: skip it, count it
                return k, None
            meta = dict(
                drive_id=drive_id, keyframe_index=rows["next"], frame_index=int(cam_ref.index),
                stamp_ns=int(cam_ref.stamp_ns), lidar_stamp_ns=int(lidar_ref.stamp_ns),
                travelled_m=float(plan.travelled_m[k]), T_world_cam=plan.T_world_cam[k],
                T_world_lidar=plan.T_world_cam[k] @ index.T_cam_lidar, T_cam_lidar=index.T_cam_lidar,
                source_width=int(rgb.shape[1]), source_height=int(rgb.shape[0]), K_source=calib.K,
                world_frame=index.poses.world_frame, source=log_path.name,
                camera_topic=index.camera_topic, lidar_topic=index.lidar_topic or "",
                depth_scale_m=cfg.fov.depth_scale_m,
            )
            rows["next"] += 1
            return k, pool.submit(_keyframe_row, rgb, xyz, calib.K, index.T_cam_lidar, cfg, meta)

        def result(handle):
            k, fut = handle
            return k, None if fut is None else fut.result()

        yield from in_order(inputs(), submit, result, 2 * _workers(), drain_on_error=True)


def _write_planned(log_path: Path, shard_dir: Path, cfg: ModalinkConfig, drive_id: str, key: dict,
                   on_plan: Callable[[int], None] | None, on_keyframe: Callable[[], None] | None,
                   rows_per_part: int, progress_key: dict) -> IngestResult:
    """One plan of ``log_path`` written into ``shard_dir`` (resuming parts recorded under ``progress_key``)."""
    t0 = time.perf_counter()
    done = resumable_parts(shard_dir, progress_key, rows_per_part)
    log = open_log(log_path)
    frames = None
    try:
        index = log.index(cfg.source, need_lidar=True)
        plan = plan_keyframes(index, cfg)
        if on_plan:
            on_plan(len(plan.cam_idx))
        skipped = dict(index.skipped)
        skipped.update({k: v for k, v in plan.counts.items() if k in ("unpaired_camera", "outside_poses") and v})
        warnings = list(index.warnings)
        progress = {"inputs_key": progress_key, "rows_per_part": rows_per_part, "parts": done}
        write_json_atomic(shard_dir / PROGRESS, progress)
        parts = _Parts(shard_dir, progress, rows_per_part)
        start = done[-1]["plan_end"] if done else 0  # resume after the last finished part
        images = rectified_images(log.read_images([index.camera[i] for i in plan.cam_idx[start:]]), index.camera_calibration)
        clouds = log.read_clouds([index.lidar[i] for i in plan.lidar_idx[start:]])
        # A reader whose reads may run on another thread than its index pass reads ahead on its own thread.
        frames = Prefetch(zip(images, clouds), 2 * _workers()) if getattr(log, "reads_off_thread", False) \
            else zip(images, clouds)
        try:
            for k, row in _keyframe_rows(frames, start, plan, index, cfg, drive_id, log_path, parts.written, on_keyframe):
                parts.add(k, row)
        except BaseException as exc:
            parts.sink.abort()  # the part in progress is not complete: only ended parts are resumed
            if isinstance(exc, InputError) and str(log_path) not in str(exc) \
                    and not str(exc).startswith(f"{log_path.name}: "):  # a reader's own error names the file
                raise type(exc)(f"{log_path}: {exc}") from None  # a frame's error names its topic and time only
            raise
        parts.sink.close()
        if parts.empty_clouds:
            skipped["empty_cloud"] = skipped.get("empty_cloud", 0) + parts.empty_clouds
            warnings.append(f"{parts.empty_clouds} keyframe(s) skipped: empty or all-NaN LiDAR scan")
        if parts.written == 0:
            raise InputError(f"{log_path}: every keyframe's LiDAR scan was empty; nothing to write")
        bytes_read = log.bytes_read()
        track = gnss_track(index)
    finally:
        if isinstance(frames, Prefetch):
            frames.close()
        log.close()
    manifest = _set_manifest(shard_dir, cfg, drive_id, key, plan, index, parts.written, skipped, track)
    (shard_dir / PROGRESS).unlink(missing_ok=True)
    write_json_atomic(shard_dir / MANIFEST, manifest)
    return IngestResult(drive_id, shard_dir, parts.written, manifest["skipped"], bytes_read,
                        time.perf_counter() - t0, warnings=warnings, manifest=manifest)


def _set_manifest(shard_dir: Path, cfg: ModalinkConfig, drive_id: str, key: dict, plan, index, keyframes: int,
                  skipped: dict, track) -> dict:
    """The shard set's manifest (written last: its presence means the set is complete)."""
    manifest = {
        "schema": SHARD_SET_CONTRACT.name, "schema_version": str(SHARD_SET_CONTRACT),
        "shard_schema": SHARD_CONTRACT.name, "shard_schema_version": str(SHARD_CONTRACT),
        "drive_id": drive_id, "inputs_key": key,
        "inputs": [key["input"]], "config": cfg.to_dict(),
        "counts": {**{k: int(v) for k, v in plan.counts.items()}, "keyframes": keyframes},
        "skipped": {k: int(v) for k, v in skipped.items()},
        "drive_length_m": round(plan.drive_length_m, 3),
        "world_frame": index.poses.world_frame, "pose_source": index.pose_source,
        "camera_topic": index.camera_topic, "lidar_topic": index.lidar_topic,
        "calibration_source": index.calibration_source,
        "parts": describe_parts(sorted(shard_dir.glob("part-*.parquet"))),
    }
    if track is not None:
        manifest["gnss_track"] = track  # build-map georeferences the map with it
    return seal(manifest)


def _workers() -> int:
    return max(1, min(4, os.cpu_count() or 1))


def _keyframe_row(rgb: np.ndarray, xyz: np.ndarray, K: np.ndarray, T_cam_lidar: np.ndarray,
                  cfg: ModalinkConfig, meta: dict) -> dict:
    """FoV transform of one keyframe and its encoded shard row (runs on the ingest thread pool)."""
    fov = fov_transform(rgb, xyz, K, T_cam_lidar, cfg.fov)
    return record_to_row(KeyframeRecord(
        K=fov.K, rgb=fov.rgb, depth_m=fov.depth_m, mask=fov.mask, scan_xyz=fov.scan_xyz,
        scan_range_unit_m=scan_unit_for(cfg.fov.max_depth_m), crop_top=fov.crop_top, crop_bottom=fov.crop_bottom, **meta))
