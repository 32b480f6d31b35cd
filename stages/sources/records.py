"""Typed records every log reader produces, whatever the format (MCAP, ROS 1 bag, ROS 2 bag, KITTI).

A reader first builds a light :class:`DriveIndex` (topics, sensor stamps, poses, calibration) without
decoding any image or cloud; ingest picks keyframes from it, then asks the reader for just those
heavy messages through :class:`SensorRef` handles.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from schemas.errors import InputError


class PlannedStampMismatch(InputError):
    """An image or cloud read for a keyframe has another header stamp than the one planning gave it from its
    log time (the log's log-time-to-stamp offset is not constant). Ingest then plans the log again from the
    message headers."""


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a log: its message type, message count and time span (log time, ns)."""

    topic: str
    msgtype: str
    count: int
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def rate_hz(self) -> float | None:
        """Mean message rate, or None when it cannot be computed."""
        if self.count < 2 or self.first_ns is None or self.last_ns is None or self.last_ns <= self.first_ns:
            return None
        return (self.count - 1) / ((self.last_ns - self.first_ns) * 1e-9)


@dataclass(frozen=True)
class SensorRef:
    """A heavy message (image or cloud) not yet decoded: its stamp and a reader-private handle."""

    topic: str
    index: int  # position among this topic's messages in the log (0-based)
    stamp_ns: int
    handle: Any = None


@dataclass
class PoseSamples:
    """Raw pose samples of one body in a world frame: ``T_world_body[i]`` at ``stamps_ns[i]``."""

    stamps_ns: np.ndarray  # (N,) int64, strictly increasing after the reader's clean-up
    T_world_body: np.ndarray  # (N, 4, 4) float64
    world_frame: str
    body_frame: str
    source: str  # topic (or file) the samples came from


@dataclass
class CameraCalibration:
    """Pinhole intrinsics of the camera images as used: rectified ones (KITTI, ROS ``image_rect``), or raw
    ones with ``rectification``, the remap that brings them into ``K`` (stages/sources/rectify.py)."""

    K: np.ndarray  # (3, 3)
    width: int
    height: int
    frame_id: str = ""
    distortion: np.ndarray | None = None  # the raw camera's coefficients, as recorded
    distortion_model: str = ""
    rectification: object | None = None  # stages.sources.rectify.Rectification, or None: images used as read


@dataclass
class DriveIndex:
    """Everything light about a drive: which topics, sensor stamps, trajectory and calibration."""

    log_path: Path
    drive_id: str
    camera_topic: str
    lidar_topic: str | None
    pose_source: str | None
    camera: list[SensorRef]
    lidar: list[SensorRef]
    poses: PoseSamples | None
    camera_calibration: CameraCalibration | None
    T_body_cam: np.ndarray | None  # (4, 4): camera frame -> pose body frame
    T_cam_lidar: np.ndarray | None  # (4, 4): LiDAR frame -> camera frame
    skipped: dict[str, int] = field(default_factory=dict)  # reason -> count
    warnings: list[str] = field(default_factory=list)
    calibration_source: str = ""  # e.g. '/tf_static' or 'calib_velo_to_cam.txt'
    gnss: Any = None  # stages.sources.gnss.GnssFixes of the log's GNSS (NavSatFix, OXTS), None without one


class DriveLog(Protocol):
    """A drive log opened for reading. Readers are streaming: memory stays bounded whatever the size."""

    path: Path

    def topics(self) -> list[TopicInfo]:
        """All topics with types, counts and spans."""

    def index(self, config: Any, need_lidar: bool = True) -> DriveIndex:
        """Build the light index; ``config`` is a ``schemas.config.SourceConfig``."""

    def read_images(self, refs: list[SensorRef]) -> Any:
        """Yield ``(ref, rgb)`` with rgb an (H, W, 3) uint8 RGB array, in log order."""

    def read_clouds(self, refs: list[SensorRef]) -> Any:
        """Yield ``(ref, xyz)`` with xyz an (N, 3) float32 array in the LiDAR frame, non-finite points dropped."""

    def bytes_read(self) -> int:
        """Bytes this reader has read from disk so far (for the ingest bench)."""

    def close(self) -> None:
        """Release file handles."""


class ClosingReader:
    """Makes a reader a context manager: ``with open_log(path) as log: ...`` closes it on the way out."""

    def close(self) -> None:  # overridden by each reader
        """Release file handles."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
