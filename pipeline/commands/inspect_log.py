"""`modalink inspect LOG`: topics, types, counts, rates, the roles modalink would use, and the calibration."""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from pipeline.config import config_from_options, config_options, with_section
from pipeline.outputs import check_outputs
from schemas.errors import InputError


def _matrix_lines(M: np.ndarray, indent: str = "    ") -> list[str]:
    return [indent + "[" + " ".join(f"{v:+.6f}" for v in row) + "]" for row in M]


def _rpy_deg(R: np.ndarray) -> np.ndarray:
    import warnings

    from scipy.spatial.transform import Rotation

    with warnings.catch_warnings():  # gimbal lock (pitch +-90 deg) is normal for LiDAR->optical frames
        warnings.simplefilter("ignore")
        return Rotation.from_matrix(R).as_euler("xyz", degrees=True)


def _kind(path: Path) -> str:
    if path.is_file():
        return {".mcap": "MCAP", ".bag": "ROS 1 bag"}.get(path.suffix.lower(), "file")
    return "ROS 2 bag" if (path / "metadata.yaml").is_file() else "KITTI raw drive"


def _candidates_table(ui, cands: dict, chosen: dict, open_roles: list[str]) -> None:
    """Each role's candidate topics, the one used (chosen, the only one, the best pose type) and its flag."""
    from stages.sources.role_candidates import ROLE_FLAGS

    def uses(role: str, found: list) -> str:
        if chosen.get(role):
            return chosen[role]
        return "? (several fit)" if role in open_roles else (found[0][0] if found else "-")

    rows = [[role, uses(role, found), ", ".join(t for t, _ in found) or "-", ROLE_FLAGS[role]]
            for role, found in cands.items()]
    ui.info("role candidates:")
    ui.table(["role", "uses", "candidates", "flag"], rows)


def _index_or_candidates(ui, log, topics, source_cfg, log_path: Path):
    """The log's index; or, where several topics fit a role and no flag chooses, the candidates (None)."""
    from schemas.errors import InputError
    from stages.sources.role_candidates import (CONFIG_KEYS, ROLE_FLAGS, camera_info_for, role_candidates,
                                                unresolved_roles)

    cands = role_candidates(topics)
    # a camera-only log (no PointCloud2 at all) is what localize reads: shown, with what it cannot do
    need_lidar = bool(cands.get("lidar")) or getattr(source_cfg, "lidar_topic", None) is not None
    if not need_lidar:
        ui.warn(f"{log_path.name}: no LiDAR topic (sensor_msgs/PointCloud2): enough for `modalink localize`, not for "
                "`modalink ingest`, which maps the LiDAR")
    try:
        idx = log.index(source_cfg, need_lidar=need_lidar)
    except InputError:
        open_roles = unresolved_roles(cands, source_cfg)
        if not open_roles:
            raise
        _candidates_table(ui, cands, {r: getattr(source_cfg, CONFIG_KEYS[r], None) for r in cands}, open_roles)
        example = " ".join(f"{ROLE_FLAGS[r]} {cands[r][0][0]}" for r in open_roles)
        ui.info(f"several topics fit {', '.join(open_roles)}: choose with {', '.join(ROLE_FLAGS[r] for r in open_roles)} "
                f"(e.g. modalink inspect {log_path} {example}); the calibration shows once each role has one topic")
        return None
    if any(len(found) > 1 for found in cands.values()):
        _candidates_table(ui, cands, {"camera": idx.camera_topic, "lidar": idx.lidar_topic,
                                      "pose": idx.poses.source if idx.poses is not None else None,
                                      "camera_info": getattr(source_cfg, "camera_info_topic", None)
                                      or camera_info_for(cands["camera_info"], idx.camera_topic)}, [])
    return idx


@click.command(name="inspect")
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--camera-topic", default=None, help="Camera topic when several fit (Image or CompressedImage).")
@click.option("--camera-info-topic", default=None, help="CameraInfo topic when several fit.")
@click.option("--lidar-topic", default=None, help="LiDAR topic when several fit (PointCloud2).")
@click.option("--pose-topic", default=None, help="Pose topic (Odometry, PoseStamped, /tf or NavSatFix).")
@click.option("--preview", "preview_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write a PNG of a few keyframes as ingest would make them (RGB, depth over RGB, depth, mask).")
@click.option("--preview-frames", type=click.IntRange(min=1), default=3, show_default=True, help="Keyframes in the preview.")
@config_options
@click.pass_obj
def command(ui, log_path: Path, camera_topic, camera_info_topic, lidar_topic, pose_topic, preview_path,
            preview_frames, preset, config_path, overrides) -> None:
    """Print LOG's topics, rates, the roles modalink would use and the calibration it found."""
    from stages.sources.open import drive_id_for, open_log

    cfg = with_section(config_from_options(preset, config_path, overrides), "source", camera_topic=camera_topic,
                       camera_info_topic=camera_info_topic, lidar_topic=lidar_topic, pose_topic=pose_topic)
    check_outputs([("--preview", preview_path)], [("the log", log_path)])
    log = open_log(log_path)
    try:
        size = sum(f.stat().st_size for f in log_path.rglob("*") if f.is_file()) if log_path.is_dir() \
            else log_path.stat().st_size
        ui.info(f"{log_path}  ({_kind(log_path)}, {size / 1e6:.1f} MB)  drive id: {drive_id_for(log_path)}")
        topics = log.topics()
        rows = []
        for t in topics:
            span = (t.last_ns - t.first_ns) * 1e-9 if t.first_ns is not None and t.last_ns is not None else None
            rows.append([t.topic, t.msgtype, t.count, f"{t.rate_hz:.2f}" if t.rate_hz else "-",
                         f"{span:.2f}" if span is not None else "-"])
        ui.table(["topic", "type", "count", "rate_hz", "span_s"], rows)
        idx = _index_or_candidates(ui, log, topics, cfg.source, log_path)
        if idx is None:
            return
        types = {t.topic: t.msgtype for t in topics}
        ui.info("roles:")
        ui.info(f"  camera       {idx.camera_topic} ({types.get(idx.camera_topic, '?')}), {len(idx.camera)} frames")
        if idx.lidar_topic:
            ui.info(f"  lidar        {idx.lidar_topic} ({types.get(idx.lidar_topic, '?')}), {len(idx.lidar)} scans")
        else:
            ui.info("  lidar        none")
        if idx.poses is not None:
            p = idx.poses
            travelled = float(np.linalg.norm(np.diff(p.T_world_body[:, :3, 3], axis=0), axis=1).sum())
            ui.info(f"  pose         {p.source}: {p.body_frame} in {p.world_frame}, {p.stamps_ns.size} samples, "
                    f"{travelled:.1f} m travelled")
        cal = idx.camera_calibration
        ui.info(f"calibration ({idx.calibration_source or 'camera_info'}):")
        ui.info(f"  camera frame {cal.frame_id or '-'}, image {cal.width}x{cal.height}")
        if cal.rectification is not None:
            ui.info(f"  {cal.rectification.describe()}")
        ui.info("  K =")
        for line in _matrix_lines(cal.K):
            ui.info(line)
        for name, T in (("T_cam_lidar (LiDAR -> camera)", idx.T_cam_lidar), ("T_body_cam (camera -> body)", idx.T_body_cam)):
            if T is None:
                continue
            ui.info(f"  {name} =")
            for line in _matrix_lines(T):
                ui.info(line)
            t, rpy = T[:3, 3], _rpy_deg(T[:3, :3])
            ui.info(f"    translation [{t[0]:+.4f} {t[1]:+.4f} {t[2]:+.4f}] m, "
                    f"roll/pitch/yaw [{rpy[0]:+.3f} {rpy[1]:+.3f} {rpy[2]:+.3f}] deg")
        for k, v in sorted(idx.skipped.items()):
            ui.info(f"  skipped {k}: {v}")
        for w in idx.warnings:
            ui.warn(w)
        # one camera image read as ingest reads it: an encoding or size that ingest refuses stops here too
        from stages.sources.rectify import rectified_images

        try:
            for _ref, _rgb in rectified_images(log.read_images(idx.camera[:1]), cal, idx.camera_topic):
                pass
        except InputError as exc:
            raise InputError(f"{log_path}: {exc}") from None
        if preview_path is not None:
            import cv2

            from stages.ingest.preview import preview_from_log
            from stages.io.atomic import atomic_path

            sheet = preview_from_log(log, idx, cfg, preview_frames)
            with atomic_path(preview_path) as tmp:
                ok, buf = cv2.imencode(".png", sheet[..., ::-1])
                tmp.write_bytes(buf.tobytes())
            ui.info(f"preview of {preview_frames} keyframes -> {preview_path}")
    finally:
        log.close()
