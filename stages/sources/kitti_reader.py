"""KITTI raw drive folders (synced + rectified): image_02, velodyne_points, oxts and calib_*.txt.

Layout: ``<date>/<date>_drive_NNNN_sync/{image_02,velodyne_points,oxts}/{data/*, timestamps.txt}`` with
``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt``, ``calib_imu_to_velo.txt`` in the date folder (or the
drive folder). Data files are named by frame number; line k of a ``timestamps.txt`` belongs to the k-th
file of ``data/`` in frame-number order, so a full drive (frames 0..N-1, N lines) and a copy that keeps
only some frames and their lines (e.g. every second one) both read correctly; the frame number is kept in
each ref's handle. In a synced drive (any folder not named ``*_extract``) image_02, velodyne_points and
oxts must hold the same frame numbers; a file set that differs is refused, never paired by position.

Frames: T_cam2_velo = [I | t2] · R_rect_00 · T_cam0_velo, where P_rect_02 = K2 [I | t2] (t2 = K2⁻¹ P[:, 3],
the offset of rectified camera 2 from rectified camera 0). Then K2 · (T_cam2_velo X) reproduces the
devkit projection P_rect_02 · R_rect_00 · Tr_velo_to_cam · X. Poses: oxts lat/lon/alt/roll/pitch/yaw with
the devkit's Mercator convention (scale = cos(lat0), earth radius 6378137 m), expressed relative to the
first oxts pose, as T_world_imu.
"""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from schemas.errors import CalibrationError, InputError
from stages.sources.decode import make_T
from stages.sources.gnss import GnssFixes, oxts_fixes
from stages.sources.records import CameraCalibration, ClosingReader, DriveIndex, PoseSamples, SensorRef, TopicInfo
from stages.sources.stamp_order import keep_in_order

SENSOR_DIRS = ("image_02", "velodyne_points", "oxts")
CALIB_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")
EARTH_RADIUS_M = 6378137.0
OXTS_FIELDS = ("lat", "lon", "alt", "roll", "pitch", "yaw", "vn", "ve", "vf", "vl", "vu", "ax", "ay", "az", "af", "al",
               "au", "wx", "wy", "wz", "wf", "wl", "wu", "pos_accuracy", "vel_accuracy", "navstat", "numsats",
               "posmode", "velmode", "orimode")


def is_kitti_drive(path: Path) -> bool:
    """Whether ``path`` looks like a KITTI raw drive folder."""
    return path.is_dir() and sum((path / d).is_dir() for d in SENSOR_DIRS) >= 2


def read_calib_file(path: Path) -> dict[str, np.ndarray | None]:
    """'key: v1 v2 ...' lines -> {key: float array}; a key whose values are not all numbers (calib_time) maps
    to None."""
    out: dict[str, np.ndarray | None] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, val = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(x) for x in val.split()], dtype=np.float64)
        except ValueError:
            out[key.strip()] = None
    return out


def calib_entry(calib: dict, path: Path, key: str, size: int) -> np.ndarray:
    """``key``'s ``size`` finite numbers from a parsed calib file.

    Raises:
        CalibrationError: the key is absent, not numeric, of another length, or holds NaN/inf.
    """
    fix = "restore the file from KITTI's calibration download for this date"
    v = calib.get(key)
    if v is None:
        what = "missing" if key not in calib else "not numeric"
        raise CalibrationError(f"{path}: {key} {what}; need {size} numbers; {fix}")
    if v.size != size:
        raise CalibrationError(f"{path}: {key} has {v.size} values, need {size}; {fix}")
    if not np.isfinite(v).all():
        raise CalibrationError(f"{path}: {key} holds NaN or infinite values; {fix}")
    return v


def rotation_entry(calib: dict, path: Path, key: str) -> np.ndarray:
    """``key`` as a 3x3 rotation (orthonormal within 1e-3, determinant +1).

    Raises:
        CalibrationError: naming the file and key, with how far the matrix is from a rotation.
    """
    R = calib_entry(calib, path, key, 9).reshape(3, 3)
    err, det = float(np.abs(R @ R.T - np.eye(3)).max()), float(np.linalg.det(R))
    if err > 1e-3 or det <= 0:
        raise CalibrationError(f"{path}: {key} is not a rotation matrix (max |R·Rᵀ - I| {err:.3g}, determinant "
                               f"{det:.3g}); restore the file from KITTI's calibration download for this date")
    return R


def projection_entry(calib: dict, path: Path, key: str) -> np.ndarray:
    """``key`` as a 3x4 rectified projection P = K [I | t] with an invertible K (fx, fy > 0).

    Raises:
        CalibrationError: naming the file and key, with fx, fy and K's condition number.
    """
    P = calib_entry(calib, path, key, 12).reshape(3, 4)
    K = P[:, :3]
    cond = float(np.linalg.cond(K))
    if not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] > 0 and cond < 1e12):
        # A singular K gives inf or ~1e16-1e17 by the SVD's last rounding (CPU- and BLAS-dependent): both
        # are singular, and say so the same way everywhere.
        shown = "inf" if not cond < 1e15 else f"{cond:.3g}"
        raise CalibrationError(f"{path}: {key} has no usable intrinsics (fx {K[0, 0]:.6g}, fy {K[1, 1]:.6g}, "
                               f"condition number of its 3x3 part {shown}; need fx, fy > 0 and an invertible "
                               "matrix); restore the file from KITTI's calibration download for this date")
    return P


def calib_paths(drive: Path) -> dict[str, Path]:
    """Each of the three calibration files: in the date folder (the drive's parent), else in the drive folder.

    Raises:
        CalibrationError: naming only the missing files and the date folder they belong in.
    """
    found, missing = {}, []
    for name in CALIB_FILES:
        where = [d / name for d in (drive.parent, drive) if (d / name).is_file()]
        if where:
            found[name] = where[0]
        else:
            missing.append(name)
    if missing:
        raise CalibrationError(f"{drive.parent}: KITTI calibration file(s) missing: {', '.join(missing)}; put "
                               f"{'it' if len(missing) == 1 else 'them'} in this date folder, next to "
                               f"{drive.name}/ (KITTI ships the calib_*.txt files in each date's <date>_calib.zip)")
    return found


def few(numbers: list[int], k: int = 5) -> str:
    """The first ``k`` numbers and the count, for an error line: ``'72, 74 (2 in all)'``."""
    head = ", ".join(str(n) for n in numbers[:k])
    return f"{head}{', ...' if len(numbers) > k else ''} ({len(numbers)} in all)"


def numbered_files(data_dir: Path, ext: str) -> tuple[list[int], list[Path]]:
    """(frame numbers, files) of ``data_dir/*.ext`` in frame-number order.

    Raises:
        InputError: a file name is not a frame number, or two files are the same frame.
    """
    by_number: dict[int, Path] = {}
    for f in data_dir.glob(f"*.{ext}"):
        if not re.fullmatch(r"[0-9]+", f.stem):
            raise InputError(f"{f}: not a KITTI frame file; KITTI names each data file by its frame number "
                             f"(e.g. 0000000042.{ext}): rename or remove it")
        n = int(f.stem)
        if n in by_number:
            raise InputError(f"{data_dir}: {by_number[n].name} and {f.name} are both frame {n}; keep one of them")
        by_number[n] = f
    numbers = sorted(by_number)
    return numbers, [by_number[n] for n in numbers]


def check_stamp_lines(sensor_dir: Path, numbers: list[int], n_lines: int) -> None:
    """One timestamp line per data file, or an error naming the frames without a file or without a line."""
    if len(numbers) == n_lines:
        return
    missing = sorted(set(range(n_lines)) - set(numbers))
    past = [n for n in numbers if n >= n_lines]
    detail = ""
    if missing and not past:
        detail = f": no file for frame(s) {few(missing)}"
    elif past and not missing:
        detail = f": frame(s) {few(past)} have no timestamp line"
    raise InputError(f"{sensor_dir}: {len(numbers)} data file(s) but {n_lines} timestamp line(s){detail}; KITTI "
                     "numbers frames by their timestamps.txt line (a copy that keeps some frames keeps one line per "
                     "kept file, in order): restore the missing files or lines")


def check_same_frames(drive: Path, frames: dict[str, list[int]]) -> None:
    """In a synced drive every sensor folder holds the same frame numbers (checked against the first one).

    Raises:
        InputError: naming both folders and the first frame numbers only one of them has, with counts.
    """
    (ref, ref_numbers), *others = frames.items()
    for sub, numbers in others:
        only_ref = sorted(set(ref_numbers) - set(numbers))
        only_sub = sorted(set(numbers) - set(ref_numbers))
        if only_ref or only_sub:
            parts = [f"frame(s) {few(nums)} only in {name}/data"
                     for name, nums in ((ref, only_ref), (sub, only_sub)) if nums]
            raise InputError(f"{drive}: {ref} and {sub} hold different frames: {'; '.join(parts)}; a synced KITTI "
                             "drive has each frame in every sensor folder (frames are paired by number): restore or "
                             "remove files so the frame numbers match")


def parse_timestamps(path: Path) -> np.ndarray:
    """KITTI 'YYYY-MM-DD HH:MM:SS.fffffffff' lines -> (N,) int64 ns since the epoch (UTC)."""
    lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
    try:
        return np.array([np.datetime64(ln.replace(" ", "T"), "ns").astype(np.int64) for ln in lines], dtype=np.int64)
    except ValueError as exc:
        raise InputError(f"{path}: unreadable timestamp ({exc}); expected 'YYYY-MM-DD HH:MM:SS.nnnnnnnnn' lines") from None


def parse_oxts_record(path: Path, text: str) -> list[float]:
    """The 30 numbers of one KITTI oxts record (oxts/dataformat.txt); lat..yaw must be finite.

    Raises:
        InputError: another count of values, or a value that is not a number, named by line and field.
    """
    tokens = [(ln, tok) for ln, line in enumerate(text.splitlines(), 1) for tok in line.split()]
    fix = "restore the file from the KITTI download (one line of 30 numbers, see oxts/dataformat.txt)"
    if len(tokens) != len(OXTS_FIELDS):
        raise InputError(f"{path}: oxts record has {len(tokens)} values, expected {len(OXTS_FIELDS)}; {fix}")
    values = []
    for i, (ln, tok) in enumerate(tokens):
        try:
            values.append(float(tok))
        except ValueError:
            raise InputError(f"{path}: line {ln}, value {i + 1} ({OXTS_FIELDS[i]}) is {tok!r}, not a number; "
                             f"{fix}") from None
        if i < 6 and not math.isfinite(values[-1]):
            raise InputError(f"{path}: line {ln}, value {i + 1} ({OXTS_FIELDS[i]}) is {tok!r}; the pose needs "
                             f"finite lat, lon, alt, roll, pitch, yaw: {fix}")
    return values


def oxts_to_poses(oxts: np.ndarray) -> np.ndarray:
    """(N, >=6) oxts rows [lat, lon, alt, roll, pitch, yaw, ...] -> (N, 4, 4) T_world_imu (devkit convention),
    relative to the first pose."""
    lat, lon, alt = oxts[:, 0], oxts[:, 1], oxts[:, 2]
    roll, pitch, yaw = oxts[:, 3], oxts[:, 4], oxts[:, 5]
    scale = math.cos(math.radians(lat[0]))
    tx = scale * lon * math.pi * EARTH_RADIUS_M / 180.0
    ty = scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * math.pi / 360.0))
    n = lat.shape[0]
    # R = Rz(yaw) . Ry(pitch) . Rx(roll), the devkit's convention.
    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1)).as_matrix()
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, :3] = R
    T[:, :3, 3] = np.stack([tx, ty, alt], axis=1)
    return np.linalg.inv(T[0])[None] @ T


def kitti_calibration(paths: dict[str, Path]) -> tuple[CameraCalibration, np.ndarray, np.ndarray]:
    """(camera_02 calibration, T_cam2_velo, T_velo_imu) from the three calib files (:func:`calib_paths`)."""
    c2c_path, v2c_path, i2v_path = (paths[f] for f in CALIB_FILES)
    c2c, v2c, i2v = read_calib_file(c2c_path), read_calib_file(v2c_path), read_calib_file(i2v_path)
    P2 = projection_entry(c2c, c2c_path, "P_rect_02")
    R0 = rotation_entry(c2c, c2c_path, "R_rect_00")
    size = calib_entry(c2c, c2c_path, "S_rect_02", 2)
    if not (size >= 1).all():
        raise CalibrationError(f"{c2c_path}: S_rect_02 is {size[0]:g} x {size[1]:g}; need the image width and "
                               "height in pixels")
    T_cam0_velo = make_T(rotation_entry(v2c, v2c_path, "R"), calib_entry(v2c, v2c_path, "T", 3))
    T_velo_imu = make_T(rotation_entry(i2v, i2v_path, "R"), calib_entry(i2v, i2v_path, "T", 3))
    K = P2[:, :3].copy()
    T_cam2_rect0 = make_T(np.eye(3), np.linalg.solve(K, P2[:, 3]))
    T_cam2_velo = T_cam2_rect0 @ make_T(R0, np.zeros(3)) @ T_cam0_velo
    calib = CameraCalibration(K=K, width=int(round(size[0])), height=int(round(size[1])), frame_id="camera_02")
    return calib, T_cam2_velo, T_velo_imu


class KittiFile(NamedTuple):
    """A KITTI frame's handle: the number in its file name and the file."""

    number: int
    path: str


class KittiDriveLog(ClosingReader):
    """A KITTI raw drive folder read as a drive log (a context manager)."""

    def __init__(self, path: Path, drive_id: str | None = None) -> None:
        from stages.sources.open import drive_id_for

        self.path = Path(path)
        self.drive_id = drive_id or drive_id_for(self.path)
        self.name = self.path.name
        self._bytes = 0

    def _sensor(self, sub: str, ext: str, required: bool = True) -> tuple[list[Path], np.ndarray] | None:
        """(files in frame-number order, their stamps) of one sensor folder; None if it is absent and optional."""
        d = self.path / sub
        if not d.is_dir():
            if required:
                raise InputError(f"{self.path}: KITTI folder has no {sub}/ (needs {', '.join(SENSOR_DIRS)})")
            return None
        numbers, files = numbered_files(d / "data", ext)
        stamps = self._stamps(d)
        check_stamp_lines(d, numbers, len(stamps))
        return files, stamps

    def _stamps(self, d: Path) -> np.ndarray:
        """A sensor folder's stamps: timestamps.txt, else the middle of each sweep (timestamps_start/_end)."""
        ts_path = d / "timestamps.txt"
        start, end = d / "timestamps_start.txt", d / "timestamps_end.txt"
        if ts_path.is_file():
            self._bytes += ts_path.stat().st_size
            return parse_timestamps(ts_path)
        if start.is_file() and end.is_file():
            a, b = parse_timestamps(start), parse_timestamps(end)
            if a.shape != b.shape:
                raise InputError(f"{d}: timestamps_start.txt and timestamps_end.txt have {a.size} and {b.size} lines")
            return a + (b - a) // 2
        raise InputError(f"{d}: timestamps.txt missing; KITTI raw needs one stamp line per data file")

    def _check_frames(self, sensors: dict[str, list[Path]]) -> None:
        """Refuse a synced drive whose sensor folders hold different frame numbers."""
        if not self.path.name.endswith("_extract"):
            check_same_frames(self.path, {sub: [int(f.stem) for f in files] for sub, files in sensors.items()})

    def topics(self) -> list[TopicInfo]:
        """The three sensors as pseudo-topics with counts and spans."""
        out = []
        for sub, ext, mt in (("image_02", "png", "kitti/image_png"), ("velodyne_points", "bin", "kitti/velodyne_bin"),
                             ("oxts", "txt", "kitti/oxts_txt")):
            s = self._sensor(sub, ext, required=False)
            if s is not None:
                files, st = s
                out.append(TopicInfo(sub, mt, len(files), int(st.min()) if len(st) else None,
                                     int(st.max()) if len(st) else None))
        return out

    def _refs(self, topic: str, files: list[Path], stamps: np.ndarray, skipped: dict, warnings: list,
              policy: str = "error") -> list[SensorRef]:
        refs = [SensorRef(topic=topic, index=k, stamp_ns=int(s), handle=KittiFile(int(f.stem), str(f)))
                for k, (f, s) in enumerate(zip(files, stamps))]
        role = "camera" if topic == "image_02" else "lidar"
        keep = keep_in_order(np.asarray(stamps, dtype=np.int64), f"{topic}/timestamps.txt", policy, skipped, warnings,
                             role, what="frame")
        return [refs[i] for i in keep]

    def index(self, config=None, need_lidar: bool = True) -> DriveIndex:
        """Stamps of every image and scan, the oxts trajectory and the calibration chain."""
        skipped: dict[str, int] = {}
        warnings: list[str] = []
        policy = getattr(config, "backwards_stamps", "error")
        cam_files, cam_st = self._sensor("image_02", "png")
        camera = self._refs("image_02", cam_files, cam_st, skipped, warnings, policy)
        lidar: list[SensorRef] = []
        if need_lidar:
            lid_files, lid_st = self._sensor("velodyne_points", "bin")
            lidar = self._refs("velodyne_points", lid_files, lid_st, skipped, warnings, policy)
        ox = self._sensor("oxts", "txt", required=need_lidar)
        sensors = {"image_02": cam_files}
        if need_lidar:
            sensors["velodyne_points"] = lid_files
        if ox is not None:
            sensors["oxts"] = ox[0]
        self._check_frames(sensors)
        poses = gnss = None
        if ox is not None:
            poses, gnss = self._poses(*ox, policy, skipped, warnings)
        calib, T_cam2_velo, T_velo_imu = kitti_calibration(calib_paths(self.path))
        T_body_cam = np.linalg.inv(T_cam2_velo @ T_velo_imu)  # T_imu_cam2
        return DriveIndex(
            log_path=self.path, drive_id=self.drive_id, camera_topic="image_02",
            lidar_topic="velodyne_points" if need_lidar else None, pose_source="oxts" if poses is not None else None,
            camera=camera, lidar=lidar, poses=poses, camera_calibration=calib, T_body_cam=T_body_cam,
            # the calibration files are there either way: a camera-only read (localize) crops like ingest
            T_cam_lidar=T_cam2_velo, skipped=skipped, warnings=warnings,
            calibration_source="calib_cam_to_cam.txt + calib_velo_to_cam.txt + calib_imu_to_velo.txt", gnss=gnss)

    def _poses(self, files: list[Path], stamps: np.ndarray, policy: str, skipped: dict,
               warnings: list) -> tuple[PoseSamples, GnssFixes]:
        """The oxts trajectory (T_world_imu, in stamp order under the stamp rule) and its GNSS fixes."""
        rows = []
        for f in files:
            txt = f.read_text()
            self._bytes += len(txt)
            rows.append(parse_oxts_record(f, txt))
        T = oxts_to_poses(np.asarray([r[:6] for r in rows]))
        keep = keep_in_order(stamps, "oxts/timestamps.txt", policy, skipped, warnings, "pose", what="record")
        poses = PoseSamples(stamps_ns=stamps[keep], T_world_body=T[keep], world_frame="kitti_oxts_first",
                            body_frame="imu", source="oxts")
        gnss = oxts_fixes(stamps, rows)
        if gnss.warning():
            warnings.append(gnss.warning())
        return poses, gnss

    def read_images(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, np.ndarray]]:
        """Yield ``(ref, rgb)`` (H, W, 3) uint8 from the PNGs."""
        import cv2

        for r in refs:
            path = Path(r.handle.path)
            buf = np.fromfile(path, dtype=np.uint8)
            self._bytes += buf.size
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
            if img is None:
                raise InputError(f"{path}: cannot decode this PNG; the file is corrupt")
            yield r, np.ascontiguousarray(img[:, :, ::-1])

    def read_clouds(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, np.ndarray]]:
        """Yield ``(ref, xyz)`` (N, 3) float32 from the Velodyne .bin scans (x, y, z, reflectance)."""
        for r in refs:
            path = Path(r.handle.path)
            raw = np.fromfile(path, dtype=np.float32)
            self._bytes += raw.nbytes
            if raw.size % 4:
                raise InputError(f"{path}: {raw.size * 4} bytes is not a whole number of 16-byte points; truncated scan")
            xyz = raw.reshape(-1, 4)[:, :3]
            yield r, np.ascontiguousarray(xyz[np.isfinite(xyz).all(axis=1)])

    def bytes_read(self) -> int:
        """Bytes of data files read so far."""
        return self._bytes

    def close(self) -> None:
        """Nothing to release (files are opened per read)."""
