"""Open any supported drive log by what the path is: .mcap, .bag, ROS 2 bag folder or KITTI drive folder."""
from __future__ import annotations

import re
from pathlib import Path

from schemas.errors import InputError
from stages.sources.records import DriveLog

SUPPORTED = ("an .mcap file, a ROS 1 .bag file, a ROS 2 bag folder (with metadata.yaml) "
             "or a KITTI raw drive folder (image_02/, velodyne_points/, oxts/)")


def drive_id_for(path: Path) -> str:
    """A safe drive name from the file or folder name ('town0_drive1.mcap' -> 'town0_drive1')."""
    p = Path(path)
    name = p.name if p.is_dir() else p.stem
    if not name:
        name = p.resolve().name
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._-")
    return (safe or "drive")[:128]


def open_log(path: Path) -> DriveLog:
    """Open ``path`` with the reader its kind needs.

    Raises:
        InputError: the path is missing or of no supported kind (says which kinds are).
    """
    from stages.sources.kitti_reader import is_kitti_drive

    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file or folder; give {SUPPORTED}")
    if p.is_file():
        suffix = p.suffix.lower()
        if suffix == ".mcap":
            from stages.sources.mcap_reader import McapDriveLog

            return McapDriveLog(p)
        if suffix == ".bag":
            from stages.sources.rosbag_reader import RosbagDriveLog

            return RosbagDriveLog(p)
        if suffix in (".db3", ".yaml") and (p.parent / "metadata.yaml").is_file():
            from stages.sources.rosbag_reader import RosbagDriveLog

            return RosbagDriveLog(p.parent)
        raise InputError(f"{p}: unsupported file type {p.suffix or '(no suffix)'}; give {SUPPORTED}")
    if (p / "metadata.yaml").is_file():
        single = _single_mcap_of_bag(p)
        if single is not None:
            # An uncompressed one-file mcap-storage bag is a plain MCAP: the indexed reader skips the heavy
            # messages of non-keyframes, which rosbags' reader cannot.
            from stages.sources.mcap_reader import McapDriveLog

            return McapDriveLog(single, drive_id=drive_id_for(p))
        from stages.sources.rosbag_reader import RosbagDriveLog

        return RosbagDriveLog(p)
    if is_kitti_drive(p):
        from stages.sources.kitti_reader import KittiDriveLog

        return KittiDriveLog(p)
    drives = sorted(c.name for c in p.iterdir() if c.is_dir() and is_kitti_drive(c))
    if drives:
        raise InputError(f"{p}: this folder holds KITTI drive folders ({', '.join(drives[:5])}"
                         f"{', ...' if len(drives) > 5 else ''}); give one drive folder")
    raise InputError(f"{p}: folder is neither a ROS 2 bag (no metadata.yaml) nor a KITTI drive "
                     f"(no image_02/, velodyne_points/, oxts/); give {SUPPORTED}")


def _single_mcap_of_bag(bag_dir: Path) -> Path | None:
    """The bag's only data file when the ROS 2 bag uses uncompressed mcap storage, else None."""
    text = (bag_dir / "metadata.yaml").read_text(errors="replace")
    if not re.search(r"^\s*storage_identifier:\s*mcap\s*$", text, re.M):
        return None
    if re.search(r"^\s*compression_mode:\s*['\"]?(FILE|MESSAGE)", text, re.M | re.I):
        return None
    files = sorted(bag_dir.glob("*.mcap"))
    return files[0] if len(files) == 1 else None
