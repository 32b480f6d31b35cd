"""Log sinks for simulated drives: MCAP with ROS 2 CDR messages (mcap's writer) or ROS 1 bags (rosbags).

Both write into a temp file beside the target and rename it on success (nothing partial is visible),
with fixed writer options and no wall-clock metadata, so the same drive gives byte-identical files.
"""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator, Protocol

from schemas.errors import InputError
from stages.io.atomic import atomic_path
from stages.simulate.messages import MessageBuilder

LIBRARY = "modalink-simulate"


class LogSink(Protocol):
    """Where a drive's messages go, in log-time order."""

    builder: MessageBuilder

    def write(self, topic: str, msgtype: str, log_time_ns: int, msg) -> None:
        """Serialise and append one message."""


class McapSink:
    """MCAP, profile ros2, ROS 2 message definitions (ros2msg) and CDR payloads."""

    # Images and clouds go into chunks of their own, so a reader gets the light topics (poses, tf) without
    # decompressing any image and reads a keyframe's image or cloud as one whole, CRC-checked chunk.
    HEAVY_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/PointCloud2")

    def __init__(self, stream, compression: str = "zstd", chunk_size: int = 1 << 20, heavy_chunks: bool = True,
                 crcs: bool = True, writer_options: dict | None = None):
        """``crcs=False`` writes chunks without CRCs, as some recorders do; ``writer_options`` go to mcap's
        Writer (e.g. ``index_types``, ``repeat_channels``: the summaries other recorders write)."""
        from mcap.writer import CompressionType, Writer

        comp = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}[compression]
        self.builder = MessageBuilder(ros1=False)
        self._w = Writer(stream, chunk_size=chunk_size, compression=comp, enable_crcs=crcs, **(writer_options or {}))
        self._w.start(profile="ros2", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._heavy_chunks = heavy_chunks

    def write(self, topic: str, msgtype: str, log_time_ns: int, msg) -> None:
        """Serialise ``msg`` as CDR and add it on ``topic``."""
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(msgtype)
            if sid is None:
                text, _md5 = self.builder.store.generate_msgdef(msgtype, ros_version=2)
                sid = self._w.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
                self._schemas[msgtype] = sid
            ch = self._w.register_channel(topic=topic, message_encoding="cdr", schema_id=sid)
            self._channels[topic] = ch
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1
        heavy = self._heavy_chunks and msgtype in self.HEAVY_TYPES
        if heavy:
            self._w.flush()  # ends the chunk in progress (a chunk with no message is not written)
        self._w.add_message(ch, log_time=int(log_time_ns), data=self.builder.serialize(msg, msgtype),
                            publish_time=int(log_time_ns), sequence=seq)
        if heavy:
            self._w.flush()

    def finish(self) -> None:
        """Write the summary section."""
        self._w.finish()


class Ros1BagSink:
    """ROS 1 bag v2.0 through rosbags.rosbag1.Writer (ROS 1 Noetic definitions and serialisation)."""

    def __init__(self, path: Path, compression: str = "none"):
        from rosbags.rosbag1 import Writer

        self.builder = MessageBuilder(ros1=True)
        self._w = Writer(path)
        if compression == "lz4":  # ROS 1 bags know bz2 and lz4; zstd is MCAP-only
            self._w.set_compression(Writer.CompressionFormat.LZ4)
        self._w.open()
        self._conns: dict[str, object] = {}

    def write(self, topic: str, msgtype: str, log_time_ns: int, msg) -> None:
        """Serialise ``msg`` in ROS 1 format and add it on ``topic``."""
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._w.add_connection(topic, msgtype, typestore=self.builder.store,
                                          latching=1 if topic == "/tf_static" else None)
            self._conns[topic] = conn
        self._w.write(conn, int(log_time_ns), self.builder.serialize(msg, msgtype))

    def finish(self) -> None:
        """Write the index and close."""
        self._w.close()


def log_format(path: Path) -> str:
    """'mcap' or 'bag' from the output suffix; anything else is an InputError."""
    suffix = Path(path).suffix.lower()
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".bag":
        return "bag"
    raise InputError(f"{path}: unknown log format '{suffix or '(none)'}'; use a .mcap (ROS 2 CDR) or .bag (ROS 1) name")


@contextlib.contextmanager
def open_sink(path: Path, compression: str = "zstd") -> Iterator[LogSink]:
    """A sink for ``path`` (.mcap or .bag) that appears only when the block finishes without error."""
    fmt = log_format(path)
    with atomic_path(Path(path)) as tmp:
        if fmt == "mcap":
            with open(tmp, "wb") as fh:
                sink = McapSink(fh, compression=compression)
                yield sink
                sink.finish()
        else:
            tmp.unlink()  # rosbags refuses to overwrite; atomic_path made an empty placeholder
            sink = Ros1BagSink(tmp, compression=compression)
            try:
                yield sink
                sink.finish()
            except BaseException:
                with contextlib.suppress(Exception):
                    sink._w.close()
                tmp.touch()  # let atomic_path clean up its temp name
                raise
