"""ROS 1 ``.bag`` files and ROS 2 bag folders (sqlite3 or mcap storage), read through rosbags' AnyReader.

Index pass: light topics are deserialised; heavy topics (images, clouds) are only stamped from the
first bytes of their raw payload (no deserialisation). ``read_images/read_clouds`` make a second pass
over just the heavy topics and deserialise only the requested messages.
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Iterator

import numpy as np

from schemas.errors import InputError
from stages.sources import decode as dec
from stages.sources import topics as tp
from stages.sources.assemble import IndexBuilder
from stages.sources.records import ClosingReader, DriveIndex, SensorRef, TopicInfo


@functools.cache
def bag_errors() -> tuple[type[BaseException], ...]:
    """What reading a damaged bag raises: rosbags' own error classes, and what its parsers let through.

    rosbags wraps most damage in ReaderError / AnyReaderError, but on truncated and bit-flipped bags its
    parsers were seen to raise KeyError (a mangled type name), UnicodeDecodeError, OSError, a corrupt
    sqlite page (apsw / sqlite3), MemoryError (a length field asking for exabytes), TypeError (a mangled
    QoS profile), AssertionError (an index entry that disagrees with its record) and SyntaxError (a mangled
    message definition, which rosbags compiles into Python); its binary parsers and decompressors can also
    raise struct.error, IndexError, EOFError, ValueError (bz2) and RuntimeError (lz4). Only rosbags calls
    run inside the ``try`` blocks that catch these, so an error in modalink's own code is not mistaken
    for a bad bag.
    """
    import sqlite3
    import struct

    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Ros1ReaderError
    from rosbags.rosbag2 import ReaderError as Ros2ReaderError
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    errors: tuple[type[BaseException], ...] = (
        AnyReaderError, Ros1ReaderError, Ros2ReaderError, SerdeError, TypesysError, sqlite3.Error, struct.error,
        KeyError, IndexError, ValueError, TypeError, AssertionError, SyntaxError, EOFError, OSError, RuntimeError,
        MemoryError)
    try:
        import apsw  # rosbags' sqlite3 storage in recent versions
    except ImportError:
        return errors
    return errors + (apsw.Error,)


def _one_line(exc: Exception, limit: int = 200) -> str:
    """An exception's text on one line (a YAML parser's message spans several, with a caret line)."""
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


class RosbagDriveLog(ClosingReader):
    """A ROS 1 bag file or a ROS 2 bag directory (a context manager); a ref's handle is its position in its topic."""

    def __init__(self, path: Path, drive_id: str | None = None) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        from stages.sources.open import drive_id_for

        self.path = Path(path)
        self.drive_id = drive_id or drive_id_for(self.path)
        self.name = self.path.name
        self.ros1 = self.path.suffix == ".bag"
        store = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        kind = "ROS 1 bag" if self.ros1 else "ROS 2 bag"
        if self.ros1 and self.path.stat().st_size == 0:
            raise InputError(f"{self.name}: the file is empty (0 bytes); it holds no {kind}")
        try:
            self._reader = AnyReader([self.path], default_typestore=store)
            self._reader.open()
        except bag_errors() as exc:
            raise InputError(f"{self.name}: cannot read this {kind} ({_one_line(exc)}); the file is corrupt or not a "
                             f"{kind}: re-record it, or repair it with `rosbag reindex` (ROS 1) / "
                             "`ros2 bag reindex` (ROS 2)") from None
        self._bytes = 0
        self._spans: dict[str, tuple[int, int]] | None = None

    def _conns(self, topics: set[str]):
        return [c for c in self._reader.connections if c.topic in topics]

    def _messages(self, topics: set[str]) -> Iterator[tuple[object, int, bytes]]:
        try:
            for conn, t, raw in self._reader.messages(connections=self._conns(topics)):
                self._bytes += len(raw)
                yield conn, t, raw
        except bag_errors() as exc:
            raise InputError(f"{self.name}: error while reading messages ({type(exc).__name__}: {_one_line(exc)}); "
                             "the bag is corrupt or truncated: re-record or reindex it") from None

    def _deserialize(self, raw: bytes, conn, stamp: int):
        try:
            return self._reader.deserialize(raw, conn.msgtype)
        except bag_errors() as exc:
            raise InputError(f"{self.name}: cannot deserialise {conn.msgtype} on {conn.topic} at {stamp} ns "
                             f"({_one_line(exc)}); the message is corrupt") from None

    def topics(self, spans: bool = True) -> list[TopicInfo]:
        """Topics with types and counts; ``spans`` also reads every message's time for first/last/rate."""
        if spans and self._spans is None:
            self._spans = {}
            for conn, t, _raw in self._messages({c.topic for c in self._reader.connections}):
                lo, hi = self._spans.get(conn.topic, (t, t))
                self._spans[conn.topic] = (min(lo, t), max(hi, t))
        out = []
        for name, info in sorted(self._reader.topics.items()):
            lo, hi = (self._spans or {}).get(name, (None, None))
            out.append(TopicInfo(topic=name, msgtype=dec.normalize_msgtype(info.msgtype or ""),
                                 count=int(info.msgcount), first_ns=lo, last_ns=hi))
        return out

    def index(self, config, need_lidar: bool = True) -> DriveIndex:
        """Build the DriveIndex in one pass (heavy messages stamped from their raw prefix only)."""
        roles = tp.select_roles(self.topics(spans=False), config, self.name, need_lidar=need_lidar)
        b = IndexBuilder(self.name, roles)
        light, heavy = b.light_topics(), b.heavy_topics()
        ordinal: dict[str, int] = {}
        for conn, t, raw in self._messages(light | heavy):
            if conn.topic in light:
                b.add_light(conn.topic, t, self._deserialize(raw, conn, t))
            else:
                k = ordinal.get(conn.topic, 0)
                ordinal[conn.topic] = k + 1
                stamp, frame = dec.prefix_stamp(raw[:128], t, ros1=self.ros1)
                b.add_heavy(conn.topic, k, stamp, k, frame)
        return b.finish(self.path, self.drive_id, config, need_lidar)

    def _read(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, object, object]]:
        want: dict[tuple[str, int], SensorRef] = {(r.topic, r.handle): r for r in refs}
        if not want:
            return
        ordinal: dict[str, int] = {}
        left = len(want)
        for conn, t, raw in self._messages({r.topic for r in refs}):
            k = ordinal.get(conn.topic, 0)
            ordinal[conn.topic] = k + 1
            r = want.get((conn.topic, k))
            if r is not None:
                yield r, conn, self._deserialize(raw, conn, t)
                left -= 1
                if left == 0:
                    return

    def read_images(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, np.ndarray]]:
        """Yield ``(ref, rgb)`` for these refs, in log order."""
        for r, conn, msg in self._read(refs):
            yield r, dec.decode_any_image(msg, conn.msgtype, r.topic, r.stamp_ns)

    def read_clouds(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, np.ndarray]]:
        """Yield ``(ref, xyz)`` for these refs, in log order; an all-NaN cloud gives a (0, 3) array."""
        for r, _conn, msg in self._read(refs):
            yield r, dec.decode_pointcloud2(msg, r.topic, r.stamp_ns)

    def bytes_read(self) -> int:
        """Bytes of message payload rosbags handed us (storage overhead not counted)."""
        return self._bytes

    def close(self) -> None:
        """Close the bag."""
        try:
            self._reader.close()
        except bag_errors():  # closing twice, or a bag that failed half-way: nothing left to release
            pass
