"""A small synthetic KITTI raw drive written as real files (date folder, calib_*.txt, three sensor folders),
for tests that tamper with one file and check what the reader makes of it."""
from __future__ import annotations

from pathlib import Path

import numpy as np

T0 = "2011-09-26 13:10:{:09.6f}"
CAM_TO_CAM = {
    "R_rect_00": "9.999239e-01 9.837760e-03 -7.445048e-03 -9.869795e-03 9.999421e-01 -4.278459e-03 "
                 "7.402527e-03 4.351614e-03 9.999631e-01",
    "S_rect_02": "1.242000e+03 3.750000e+02",
    "P_rect_02": "7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 "
                 "2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03",
}
VELO_TO_CAM = {
    "R": "7.533745e-03 -9.999714e-01 -6.166020e-04 1.480249e-02 7.280733e-04 -9.998902e-01 9.998621e-01 "
         "7.523790e-03 1.480755e-02",
    "T": "-4.069766e-03 -7.631618e-02 -2.717806e-01",
}
IMU_TO_VELO = {
    "R": "9.999976e-01 7.553071e-04 -2.035826e-03 -7.854027e-04 9.998898e-01 -1.482298e-02 2.024406e-03 "
         "1.482454e-02 9.998881e-01",
    "T": "-8.086759e-01 3.195559e-01 -7.997231e-01",
}
# sensor folder, extension, stamp offset (s) from the frame's nominal time
SENSORS = (("image_02", "png", 0.004), ("velodyne_points", "bin", 0.0), ("oxts", "txt", 0.002))


def write_calib(path: Path, entries: dict[str, str]) -> None:
    """A KITTI calib file: a calib_time line, then ``key: values`` lines."""
    path.write_text("calib_time: 09-Jan-2012 13:57:47\n" + "".join(f"{k}: {v}\n" for k, v in entries.items()))


def oxts_line(frame: int) -> str:
    """A 30-value OXTS record 1.2 m east of frame 0 per frame (lat, lon, alt, roll, pitch, yaw, ...)."""
    vals = [49.0, 8.4 + frame * 1.2 / 73000.0, 114.0, 0.0, 0.0, 0.0] + [0.1] * 17 + [0.15, 0.03, 4, 8, 4, 4, 0]
    return " ".join(repr(v) for v in vals) + "\n"


def stamp_line(frame: int, offset_s: float) -> str:
    """The KITTI stamp of ``frame`` (10 Hz from 13:10:00) plus ``offset_s``."""
    return T0.format(frame * 0.1 + offset_s) + "000\n"


def write_drive(root: Path, frames=range(6), lines=None, name: str = "2011_09_26_drive_0001_sync") -> Path:
    """A drive folder under ``root/2011_09_26`` with one file per frame number in each sensor folder.

    Args:
        frames: the frame numbers written as data files.
        lines: the frame numbers whose stamps make up each timestamps.txt (default: ``frames``).
    """
    date = root / "2011_09_26"
    drive = date / name
    for f, entries in (("calib_cam_to_cam.txt", CAM_TO_CAM), ("calib_velo_to_cam.txt", VELO_TO_CAM),
                       ("calib_imu_to_velo.txt", IMU_TO_VELO)):
        date.mkdir(parents=True, exist_ok=True)
        write_calib(date / f, entries)
    for sub, ext, offset in SENSORS:
        (drive / sub / "data").mkdir(parents=True)
        stamps = lines if lines is not None else frames
        (drive / sub / "timestamps.txt").write_text("".join(stamp_line(k, offset) for k in stamps))
        for k in frames:
            write_frame(drive / sub / "data" / f"{k:010d}.{ext}", k)
    return drive


def write_frame(path: Path, frame: int) -> None:
    """One data file: a 4-point scan, an OXTS record, or a PNG placeholder (the index never decodes it)."""
    if path.suffix == ".bin":
        np.full((4, 4), frame, np.float32).tofile(path)
    elif path.suffix == ".txt":
        path.write_text(oxts_line(frame))
    else:
        path.write_bytes(b"\x89PNG")
