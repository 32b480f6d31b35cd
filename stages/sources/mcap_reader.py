"""MCAP reader (ROS 2 CDR, also ROS 1 encoded channels) that reads only what ingest uses, and checks it.

Records are parsed with the ``mcap`` library (``mcap.records``, its data streams, its chunk decompression
and CRC check); this module adds what the library has no call for: message-index-driven reads of single
chunks, header prefixes and byte counting.

What is read when (indexed files):

* The summary (CRC-checked) and every chunk's message indexes: log time and position of every message.
* A chunk that holds a light message ingest uses (tf, the pose topic, the first camera_info, imu with
  GPS poses) is read whole, decompressed once and CRC-checked; its image and cloud headers come along.
* A chunk that holds only images and clouds is not read in the index pass: uncompressed, the ~96-byte
  header prefix of each message gives its stamp; compressed, the message-index log time does, shifted by
  the topic's constant log-time-minus-stamp offset learnt from the chunks that were decompressed (the
  first and last chunk of each heavy topic always are). A topic whose offset is not constant is stamped
  from its headers: every chunk of it is then decompressed in the index pass (``source.heavy_stamps = "header"``
  forces that for all topics).
* ``read_images / read_clouds`` read each keyframe's chunk whole, decompress it once (chunks are kept
  until their last registered use), check its CRC and confirm the message's header stamp against the
  stamp it was planned with (a log-time estimate that was wrong raises ``PlannedStampMismatch``, and
  ingest plans the log again from the headers).

Without a summary the reader streams the file (every chunk CRC-checked, one chunk in memory at a time).
"""
from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Footer, Message, MessageIndex, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, get_chunk_data_stream

from schemas.errors import InputError
from stages.sources import decode as dec
from stages.sources import topics as tp
from stages.sources.assemble import IndexBuilder
from stages.sources.counting_file import CountingFile, RawCounting
from stages.sources.foxglove import cloud_in_frame
from stages.sources.mcap_store import PREFIX_LEN as _PREFIX, McapTypes
from stages.sources.records import ClosingReader, DriveIndex, PlannedStampMismatch, SensorRef, TopicInfo

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4
_MSG_HEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log_time, publish_time
_CACHE_MAX = 8  # decompressed chunks held at most, whatever the registered uses say


@dataclass(frozen=True)
class ChunkMessage:
    """Handle of a heavy message of an indexed file: chunk ``ci``, record offset in its records, its log
    time, and whether the stamp it was indexed with is a log-time estimate (confirmed when read)."""

    ci: int
    offset: int
    log_time: int
    estimated: bool


@dataclass(frozen=True)
class StreamMessage:
    """Handle of a heavy message of a file read as a stream (no summary): its position in the file's messages."""

    seq: int


def _messages_in(data: bytes) -> Iterator[tuple[int, Message | Schema | Channel]]:
    """(record offset, record) of the messages, schemas and channels in decompressed chunk records."""
    stream = ReadDataStream(io.BytesIO(data))
    while stream.count < len(data):
        off = stream.count
        opcode, length = stream.read1(), stream.read8()
        if off + 9 + length > len(data) or (opcode == Opcode.MESSAGE and length < _MSG_HEAD - 9):
            raise ValueError(f"record of {length} bytes at offset {off} does not fit its chunk")
        if opcode == Opcode.MESSAGE:
            yield off, Message.read(stream, length)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            rec = (Schema if opcode == Opcode.SCHEMA else Channel).read(stream)
            stream.read(length - (stream.count - off - 9))
            yield off, rec
        else:
            stream.read(length)


class McapDriveLog(McapTypes, ClosingReader):
    """A drive log in one ``.mcap`` file. See the module docstring for what is read and checked when."""

    # read_images / read_clouds may run on another thread than index() (positional reads, no
    # thread-bound handles), one thread at a time: ingest reads ahead on a thread of its own.
    reads_off_thread = True

    def __init__(self, path: Path, drive_id: str | None = None) -> None:
        from stages.sources.open import drive_id_for

        self.path = Path(path)
        self.drive_id = drive_id or drive_id_for(self.path)
        self.name = self.path.name
        self._f = CountingFile(self.path)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.chunks: list[ChunkIndex] = []
        self._cache: dict[int, bytes] = {}
        self._uses: dict[int, int] = {}  # chunk -> registered reads still to come
        self._typestores = None
        self.unverified_chunks = 0  # chunks read that were written without a CRC
        self._indexed = self._read_summary()
        self._msg_indexes: list[dict[int, list[tuple[int, int]]]] | None = None
        self._scan: tuple[dict, list] | None = None

    def _corrupt(self, what: str, offset: int) -> InputError:
        return InputError(f"{self.name}: {what} at offset {offset}: the file is corrupt; re-record it or repair "
                          f"it with `mcap recover {self.name} -o fixed.mcap`")

    # ---- summary --------------------------------------------------------------------------------

    def _read_summary(self) -> bool:
        size = self._f.size
        if size == 0:
            raise InputError(f"{self.name}: the file is empty (0 bytes); it holds no MCAP recording")
        if self._f.pread(0, 8) != MAGIC:
            raise InputError(f"{self.name}: not an MCAP file (bad magic bytes at offset 0); "
                             "give a .mcap recording, a ROS 1 .bag, a ROS 2 bag folder or a KITTI drive folder")
        tail_at = size - 8 - _FOOTER_LEN
        tail = self._f.pread(tail_at, 8 + _FOOTER_LEN) if tail_at >= 8 else b""
        if len(tail) != 8 + _FOOTER_LEN or tail[-8:] != MAGIC or tail[0] != Opcode.FOOTER:
            raise InputError(
                f"{self.name}: the MCAP file is truncated (no footer and end magic in its last bytes, "
                f"{size} bytes in all): the recording was cut off; repair it with "
                f"`mcap recover {self.name} -o fixed.mcap`")
        footer = Footer.read(ReadDataStream(io.BytesIO(tail[9:])))
        if footer.summary_start == 0:
            return False
        if not 8 <= footer.summary_start < tail_at:
            raise self._corrupt("MCAP footer points outside the file", tail_at)
        summary = self._f.pread(footer.summary_start, size - footer.summary_start)  # through the end magic
        if footer.summary_crc != 0 and zlib.crc32(summary[:-12]) != footer.summary_crc:
            raise self._corrupt("MCAP summary CRC mismatch", footer.summary_start)
        try:
            for rec in StreamReader(io.BytesIO(summary), skip_magic=True).records:
                if isinstance(rec, Schema):
                    self.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    self.channels[rec.id] = rec
                elif isinstance(rec, ChunkIndex):
                    self.chunks.append(rec)
        except (McapError, ValueError, struct.error, UnicodeDecodeError) as exc:
            raise self._corrupt(f"unreadable MCAP summary ({type(exc).__name__}: {exc})", footer.summary_start) from None
        for c in self.chunks:
            if c.chunk_start_offset + c.chunk_length + c.message_index_length > size:
                raise self._corrupt("MCAP chunk index points past the end of the file", c.chunk_start_offset)
        self.chunks.sort(key=lambda c: c.chunk_start_offset)
        # a summary without Channel records (a writer's repeat_channels=False) names no topic: the channels
        # live in the data section only, so the file is read as a stream
        return bool(self.chunks) and bool(self.channels)

    def _message_indexes(self) -> list[dict[int, list[tuple[int, int]]]]:
        """Per chunk: channel -> [(log_time, record offset)], from the message index records (optional in
        MCAP: a chunk written without them is read once here and indexed from its records)."""
        if self._msg_indexes is None:
            self._msg_indexes = []
            for ci, c in enumerate(self.chunks):
                start = c.chunk_start_offset + c.chunk_length
                out: dict[int, list[tuple[int, int]]] = {}
                if not c.message_index_offsets:
                    out = self._index_chunk(ci)
                else:
                    buf = self._f.pread(start, c.message_index_length)
                    try:
                        stream = ReadDataStream(io.BytesIO(buf))
                        while stream.count < len(buf):
                            opcode, length = stream.read1(), stream.read8()
                            if opcode == Opcode.MESSAGE_INDEX:
                                rec = MessageIndex.read(stream)
                                out[rec.channel_id] = rec.records
                            else:
                                stream.read(length)
                    except (McapError, ValueError, struct.error) as exc:
                        raise self._corrupt(f"unreadable MCAP message index ({type(exc).__name__})", start) from None
                self._msg_indexes.append(out)
        return self._msg_indexes

    def _index_chunk(self, ci: int) -> dict[int, list[tuple[int, int]]]:
        """channel -> [(log_time, record offset)] of chunk ``ci``, from its own records (read and CRC-checked)."""
        out: dict[int, list[tuple[int, int]]] = {}
        data = self._chunk(ci, "(a chunk without message index)", self.chunks[ci].message_start_time)
        for off, rec in self.chunk_records(ci, data):
            if isinstance(rec, Message):
                out.setdefault(rec.channel_id, []).append((rec.log_time, off))
            else:
                (self.schemas if isinstance(rec, Schema) else self.channels).setdefault(rec.id, rec)
        return out

    def chunk_records(self, ci: int, data: bytes) -> Iterator[tuple[int, Message | Schema | Channel]]:
        """(offset, record) of chunk ``ci``'s decompressed ``data`` (``_messages_in``); a record that does not
        parse is the file's corruption, named at the chunk."""
        try:
            yield from _messages_in(data)
        except (McapError, ValueError, struct.error, UnicodeDecodeError) as exc:
            raise self._corrupt(f"unreadable records inside an MCAP chunk ({exc})",
                                self.chunks[ci].chunk_start_offset) from None

    # ---- chunks ---------------------------------------------------------------------------------

    def _chunk(self, ci: int, topic: str, log_time: int) -> bytes:
        """Decompressed, CRC-checked records of chunk ``ci`` (read for a message on ``topic``)."""
        if ci in self._cache:
            return self._cache[ci]
        c = self.chunks[ci]
        raw = self._f.pread(c.chunk_start_offset, c.chunk_length)
        where = f"the MCAP chunk at offset {c.chunk_start_offset} (holding {topic} at log time {log_time} ns)"
        if len(raw) != c.chunk_length or raw[0] != Opcode.CHUNK:
            raise InputError(f"{self.name}: {where} is missing where the index points: the file is corrupt; "
                             f"re-record it or repair it with `mcap recover {self.name} -o fixed.mcap`")
        try:
            stream = ReadDataStream(io.BytesIO(raw))  # a BytesIO over bytes shares them: no copy
            stream.read(9)  # opcode and record length, checked above
            chunk = Chunk.read(stream)
            stream, n = get_chunk_data_stream(chunk, validate_crc=True)
            data = stream.read(n)
        except CRCValidationError:
            raise InputError(f"{self.name}: CRC mismatch in {where}: the file is corrupt; re-record it or repair "
                             f"it with `mcap recover {self.name} -o fixed.mcap`") from None
        except Exception as exc:  # noqa: BLE001 - decompressors raise their own types on corrupt bytes
            raise InputError(f"{self.name}: undecodable {where} ({type(exc).__name__}): the file is corrupt; "
                             f"re-record it or repair it with `mcap recover {self.name} -o fixed.mcap`") from None
        if chunk.uncompressed_crc == 0:
            self.unverified_chunks += 1
        if self._uses.get(ci, 0) > 0 and len(self._cache) < _CACHE_MAX:
            self._cache[ci] = data
        return data

    def _used(self, ci: int) -> None:
        left = self._uses.get(ci, 0) - 1
        self._uses[ci] = left
        if left <= 0:
            self._cache.pop(ci, None)

    def _record(self, data: bytes, off: int, ci: int) -> Message:
        if off + _MSG_HEAD > len(data) or data[off] != Opcode.MESSAGE:
            raise self._corrupt("MCAP message index points at no message", self.chunks[ci].chunk_start_offset)
        (length,) = struct.unpack_from("<Q", data, off + 1)
        if off + 9 + length > len(data) or length < _MSG_HEAD - 9:
            raise self._corrupt("MCAP message record runs past its chunk", self.chunks[ci].chunk_start_offset)
        stream = io.BytesIO(data)  # shares ``data``; only the message's own bytes are copied, once
        stream.seek(off + 9)
        return Message.read(ReadDataStream(stream), length)

    # ---- topics ---------------------------------------------------------------------------------

    def topics(self) -> list[TopicInfo]:
        """All topics with types, counts and log-time spans (from the message indexes; no message read)."""
        stats: dict[int, list] = {cid: [0, None, None] for cid in self.channels}
        if self._indexed:
            for idx in self._message_indexes():
                for cid, ents in idx.items():
                    if cid in stats and ents:
                        s, times = stats[cid], [t for t, _ in ents]
                        s[0] += len(ents)
                        s[1] = min(times) if s[1] is None else min(s[1], min(times))
                        s[2] = max(times) if s[2] is None else max(s[2], max(times))
        else:
            stats.update({cid: list(v) for cid, v in self._stream_scan()[0].items()})
        merged: dict[str, TopicInfo] = {}
        for cid, (n, lo, hi) in stats.items():  # several channels may share a topic
            topic = self.channels[cid].topic
            m = merged.get(topic) or TopicInfo(topic, self.msgtype(cid), 0, None, None)
            firsts = [x for x in (m.first_ns, lo) if x is not None]
            lasts = [x for x in (m.last_ns, hi) if x is not None]
            merged[topic] = TopicInfo(topic, m.msgtype, m.count + n, min(firsts, default=None),
                                      max(lasts, default=None))
        return sorted(merged.values(), key=lambda t: t.topic)

    # ---- streaming (no summary) -----------------------------------------------------------------

    def _stream_messages(self) -> Iterator[Message]:
        """Every message in file order, one chunk in memory at a time, every CRC checked."""
        f = CountingFile(self.path, parent=self._f)  # own handle: an image and a cloud pass may interleave
        reader = StreamReader(io.BufferedReader(RawCounting(f), 1 << 20), validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    self.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    self.channels[rec.id] = rec
                elif isinstance(rec, Message):
                    if rec.channel_id not in self.channels:
                        raise ValueError(f"message on unknown channel {rec.channel_id}")
                    yield rec
        except CRCValidationError as exc:
            raise self._corrupt(f"MCAP {type(exc.record).__name__} CRC mismatch", f._f.tell()) from None
        except (McapError, ValueError, struct.error, UnicodeDecodeError) as exc:
            raise self._corrupt(f"unreadable MCAP data ({type(exc).__name__}: {exc})", f._f.tell()) from None
        finally:
            f.close()

    def _stream_scan(self) -> tuple[dict[int, tuple[int, int, int]], list[tuple[int, int, int, bytes]]]:
        """One streaming pass, kept: per-channel (count, first, last) and (seq, channel, log time, bytes) of
        light messages (whole) and heavy ones (header prefix). Memory grows with the light topics only."""
        if self._scan is None:
            stats: dict[int, list] = {}
            kept = []
            for seq, m in enumerate(self._stream_messages()):
                st = stats.setdefault(m.channel_id, [0, m.log_time, m.log_time])
                st[0], st[1], st[2] = st[0] + 1, min(st[1], m.log_time), max(st[2], m.log_time)
                kind = self.kind(m.channel_id)
                if kind:
                    kept.append((seq, m.channel_id, m.log_time, m.data if kind == "light" else m.data[:_PREFIX]))
            self._scan = ({k: tuple(v) for k, v in stats.items()}, kept)
        return self._scan

    # ---- index ----------------------------------------------------------------------------------

    def index(self, config, need_lidar: bool = True) -> DriveIndex:
        """Build the DriveIndex (see the module docstring for what is read and what only stamped)."""
        from stages.sources.mcap_plan import IndexPass

        roles = tp.select_roles(self.topics(), config, self.name, need_lidar=need_lidar)
        b = IndexBuilder(self.name, roles)
        self.unverified_chunks = 0
        if not self._indexed:
            light, heavy, ordinal = b.light_topics(), b.heavy_topics(), {}
            # log-time order, ties in file order (see IndexPass.run)
            for seq, cid, lt, data in sorted(self._stream_scan()[1], key=lambda m: (m[2], m[0])):
                topic = self.channels[cid].topic
                if topic in light:
                    b.add_light(topic, lt, self._deserialize(cid, data, lt))
                elif topic in heavy:
                    k = ordinal[topic] = ordinal.get(topic, -1) + 1
                    stamp, frame = self.heavy_stamp(cid, data, lt)
                    b.add_heavy(topic, k, stamp, StreamMessage(seq), frame)
            return b.finish(self.path, self.drive_id, config, need_lidar)
        IndexPass(self, b, getattr(config, "heavy_stamps", "auto")).run()
        if self.unverified_chunks:
            b.warnings.append(f"{self.unverified_chunks} MCAP chunk(s) read were written without a CRC: their "
                              f"data cannot be verified (`modalink ingest --verify` checks what the file has)")
        return b.finish(self.path, self.drive_id, config, need_lidar)

    # ---- heavy reads ----------------------------------------------------------------------------

    def _read_refs(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, int, bytes]]:
        """(ref, channel_id, payload) for each ref, in the order given (file order for sorted refs)."""
        if refs and isinstance(refs[0].handle, StreamMessage):
            want = {r.handle.seq: r for r in refs}
            for seq, m in enumerate(self._stream_messages()):
                if seq in want:
                    yield want.pop(seq), m.channel_id, m.data
                    if not want:  # stop reading once the last wanted message is out
                        return
            return
        for r in refs:
            loc: ChunkMessage = r.handle
            data = self._chunk(loc.ci, r.topic, loc.log_time)
            msg = self._record(data, loc.offset, loc.ci)
            self._used(loc.ci)
            where = self.chunks[loc.ci].chunk_start_offset
            if self.channels[msg.channel_id].topic != r.topic or msg.log_time != loc.log_time:
                raise self._corrupt("MCAP message record disagrees with its index", where)
            self._confirm_stamp(r, loc, msg)
            yield r, msg.channel_id, msg.data

    def _confirm_stamp(self, r: SensorRef, loc: ChunkMessage, msg: Message) -> None:
        stamp, _ = self.heavy_stamp(msg.channel_id, msg.data[:_PREFIX], msg.log_time)
        if stamp == r.stamp_ns:
            return
        if loc.estimated:
            raise PlannedStampMismatch(
                f"{self.name}: {r.topic} at log time {loc.log_time} ns has header stamp {stamp} ns, not the "
                f"{r.stamp_ns} ns its log time gave in planning (this log's log-time-to-stamp offset is not "
                f"constant); run again with --set source.heavy_stamps=header")
        raise self._corrupt(f"{r.topic} header stamp changed since indexing ({r.stamp_ns} -> {stamp} ns)",
                            self.chunks[loc.ci].chunk_start_offset)

    def _register(self, refs: list[SensorRef]) -> list[SensorRef]:
        for r in refs:
            if isinstance(r.handle, ChunkMessage):
                self._uses[r.handle.ci] = self._uses.get(r.handle.ci, 0) + 1
        return list(refs)

    def read_images(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, object]]:
        """Yield ``(ref, rgb)`` (H, W, 3) uint8 for exactly these refs, in the order given."""
        refs = self._register(refs)

        def gen():
            for r, cid, payload in self._read_refs(refs):
                yield r, dec.decode_any_image(self._deserialize(cid, payload, r.stamp_ns), self.role_type(cid), r.topic, r.stamp_ns)
        return gen()

    def read_clouds(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, object]]:
        """Yield ``(ref, xyz)`` (N, 3) float32 in the LiDAR frame; an all-NaN cloud gives a (0, 3) array."""
        refs = self._register(refs)

        def gen():
            for r, cid, payload in self._read_refs(refs):
                msg = self._deserialize(cid, payload, r.stamp_ns)
                yield r, cloud_in_frame(msg, dec.decode_pointcloud2(msg, r.topic, r.stamp_ns))
        return gen()

    def bytes_read(self) -> int:
        """Bytes read from the file so far."""
        return self._f.count

    def close(self) -> None:
        """Close the file."""
        self._cache.clear()
        self._f.close()
