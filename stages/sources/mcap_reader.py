"""MCAP reader (ROS 2 CDR, also ROS 1 encoded channels) that reads only what it needs through the indexes.

Index pass: the summary (schemas, channels, chunk indexes) and each chunk's message indexes give every
message's log time and position. Light topics (tf, camera_info, poses) are read and decoded; heavy
topics (Image, CompressedImage, PointCloud2) contribute only the ~60-byte prefix that holds their header
stamp and frame. ``read_images/read_clouds(refs)`` then seek to exactly those messages. On an
uncompressed chunk a message is read on its own; a compressed chunk is read and decompressed whole
(the last few are cached). Chunks read whole have their CRC checked; message records read on their own
are checked against the index (opcode, channel, log time). Without a summary the reader falls back to
streaming passes (CRCs checked, one chunk in memory at a time).

Format notes (MCAP spec v0): Chunk = opcode(1) len(8) start(8) end(8) usize(8) crc(4) compression(4+n)
records_len(8) records; Message = opcode(1) len(8) channel(2) sequence(4) log_time(8) publish_time(8) data.
"""
from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from schemas.errors import InputError
from stages.sources import decode as dec
from stages.sources import topics as tp
from stages.sources.assemble import IndexBuilder
from stages.sources.records import DriveIndex, SensorRef, TopicInfo

MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_MSG_INDEX, _OP_CHUNK_INDEX = 0x03, 0x04, 0x05, 0x06, 0x07, 0x08
_OP_FOOTER, _OP_STATISTICS = 0x02, 0x0B
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4
_MSG_HEAD = 1 + 8 + 2 + 4 + 8 + 8  # opcode, length, channel, sequence, log_time, publish_time
_PREFIX = 96  # bytes of a heavy message's data read in the index pass (header stamp + frame_id)
_CHUNK_CACHE = 4  # decompressed chunks kept (last used)
_WHOLE_CHUNK_FRACTION = 0.8  # read a whole chunk (and check its CRC) when we need at least this share of it


class CountingFile:
    """An unbuffered binary file that counts the bytes actually read from it."""

    def __init__(self, path: Path, parent: "CountingFile | None" = None) -> None:
        self._f = open(path, "rb", buffering=0)
        self._parent = parent  # a second handle on the same file adds its bytes to the parent's count
        self._count = 0
        self.size = os.fstat(self._f.fileno()).st_size

    @property
    def count(self) -> int:
        return self._count

    @count.setter
    def count(self, value: int) -> None:
        if self._parent is not None:
            self._parent.count += value - self._count
        self._count = value

    def pread(self, offset: int, n: int) -> bytes:
        """Exactly ``n`` bytes at ``offset`` (fewer only at end of file)."""
        self._f.seek(offset)
        chunks, left = [], n
        while left > 0:
            b = self._f.read(left)
            if not b:
                break
            chunks.append(b)
            left -= len(b)
        data = b"".join(chunks)
        self.count += len(data)
        return data

    def read(self, n: int = -1) -> bytes:
        """Sequential read (streaming fallback)."""
        b = self._f.read(n)
        self.count += len(b)
        return b

    def readinto(self, buf) -> int:
        n = self._f.readinto(buf)
        self.count += n or 0
        return n

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True

    def close(self) -> None:
        self._f.close()


@dataclass
class _Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class _Channel:
    id: int
    topic: str
    encoding: str
    schema_id: int


@dataclass
class _ChunkIdx:
    start_time: int
    end_time: int
    offset: int
    length: int
    msg_index_offsets: dict
    msg_index_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int


def _u(fmt: str, b: bytes, off: int):
    return struct.unpack_from(fmt, b, off)


def _str(b: bytes, off: int) -> tuple[str, int]:
    (n,) = _u("<I", b, off)
    return b[off + 4:off + 4 + n].decode("utf-8"), off + 4 + n


def _bytes(b: bytes, off: int, lenfmt: str = "<I") -> tuple[bytes, int]:
    (n,) = _u(lenfmt, b, off)
    w = struct.calcsize(lenfmt)
    return b[off + w:off + w + n], off + w + n


def _map_u16_u64(b: bytes, off: int) -> tuple[dict, int]:
    (n,) = _u("<I", b, off)
    off += 4
    out = {}
    end = off + n
    while off < end:
        k, v = _u("<HQ", b, off)
        out[k] = v
        off += 10
    return out, end


def _parse_schema(body: bytes) -> _Schema:
    (sid,) = _u("<H", body, 0)
    name, o = _str(body, 2)
    enc, o = _str(body, o)
    data, o = _bytes(body, o)
    return _Schema(sid, name, enc, data)


def _parse_channel(body: bytes) -> _Channel:
    cid, sid = _u("<HH", body, 0)
    topic, o = _str(body, 4)
    enc, o = _str(body, o)
    return _Channel(cid, topic, enc, sid)


def _parse_chunk_index(body: bytes) -> _ChunkIdx:
    st, et, off, ln = _u("<QQQQ", body, 0)
    mio, o = _map_u16_u64(body, 32)
    (mil,) = _u("<Q", body, o)
    comp, o = _str(body, o + 8)
    cs, us = _u("<QQ", body, o)
    return _ChunkIdx(st, et, off, ln, mio, mil, comp, cs, us)


def _iter_records(buf: bytes, start: int = 0, end: int | None = None) -> Iterator[tuple[int, int, bytes]]:
    """(opcode, record_offset, body) for each record in ``buf[start:end]``."""
    end = len(buf) if end is None else end
    off = start
    while off < end:
        if off + 9 > end:
            raise ValueError(f"record header cut off at offset {off}")
        op, ln = _u("<BQ", buf, off)
        if off + 9 + ln > end:
            raise ValueError(f"record of {ln} bytes at offset {off} runs past the end")
        yield op, off, buf[off + 9:off + 9 + ln]
        off += 9 + ln


def _decompress(compression: str, data: bytes, usize: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


class McapDriveLog:
    """A drive log in one ``.mcap`` file. See the module docstring for what is read when."""

    def __init__(self, path: Path, drive_id: str | None = None) -> None:
        from stages.sources.open import drive_id_for

        self.path = Path(path)
        self.drive_id = drive_id or drive_id_for(self.path)
        self.name = self.path.name
        self._f = CountingFile(self.path)
        self.schemas: dict[int, _Schema] = {}
        self.channels: dict[int, _Channel] = {}
        self.chunks: list[_ChunkIdx] = []
        self.channel_counts: dict[int, int] = {}
        self._chunk_cache: dict[int, bytes] = {}
        self._typestore = None
        self._indexed = self._read_summary()
        self._topic_stats: dict[str, tuple[int, int | None, int | None]] | None = None
        self._entries: list[tuple[int, dict[int, np.ndarray]]] | None = None
        self._scan: tuple[dict, list] | None = None

    # ---- errors --------------------------------------------------------------------------------

    def _corrupt(self, what: str, offset: int) -> InputError:
        return InputError(f"{self.name}: {what} at offset {offset}: the file is corrupt; re-record it or repair "
                          f"it with `mcap recover {self.name} -o fixed.mcap`")

    # ---- summary --------------------------------------------------------------------------------

    def _read_summary(self) -> bool:
        size = self._f.size
        if size == 0:
            raise InputError(f"{self.name}: the file is empty (0 bytes); it holds no MCAP recording")
        head = self._f.pread(0, 8)
        if head != MAGIC:
            raise InputError(f"{self.name}: not an MCAP file (bad magic bytes at offset 0); "
                             "give a .mcap recording, a ROS 1 .bag, a ROS 2 bag folder or a KITTI drive folder")
        tail_at = size - 8 - _FOOTER_LEN
        tail = self._f.pread(tail_at, 8 + _FOOTER_LEN) if tail_at >= 8 else b""
        if len(tail) != 8 + _FOOTER_LEN or tail[-8:] != MAGIC or tail[0] != _OP_FOOTER:
            raise InputError(
                f"{self.name}: the MCAP file is truncated (no footer and end magic in its last bytes, "
                f"{size} bytes in all): the recording was cut off; repair it with "
                f"`mcap recover {self.name} -o fixed.mcap`")
        summary_start, _summary_offset_start, summary_crc = _u("<QQI", tail, 9)
        if summary_start == 0:
            return False
        if not 8 <= summary_start < tail_at:
            raise self._corrupt("MCAP footer points outside the file", tail_at)
        summary = self._f.pread(summary_start, size - 8 - summary_start)
        if summary_crc != 0:
            crc = zlib.crc32(summary[:-4])  # spec: summary section + footer up to summary_crc
            if crc != summary_crc:
                raise self._corrupt("MCAP summary CRC mismatch", summary_start)
        try:
            for op, _off, body in _iter_records(summary, 0, len(summary) - _FOOTER_LEN):
                if op == _OP_SCHEMA:
                    s = _parse_schema(body)
                    self.schemas[s.id] = s
                elif op == _OP_CHANNEL:
                    c = _parse_channel(body)
                    self.channels[c.id] = c
                elif op == _OP_CHUNK_INDEX:
                    self.chunks.append(_parse_chunk_index(body))
                elif op == _OP_STATISTICS:
                    mc, o = _map_u16_u64(body, 8 + 2 + 4 + 4 + 4 + 4 + 8 + 8)
                    self.channel_counts = mc
        except (ValueError, struct.error, UnicodeDecodeError) as exc:
            raise self._corrupt(f"unreadable MCAP summary ({exc})", summary_start) from None
        if not self.chunks:
            return False
        for c in self.chunks:
            if c.offset + c.length + c.msg_index_length > size:
                raise self._corrupt("MCAP chunk index points past the end of the file", c.offset)
        self.chunks.sort(key=lambda c: c.offset)
        return True

    # ---- typestore / decoding -------------------------------------------------------------------

    def _store(self):
        if self._typestore is None:
            from rosbags.typesys import Stores, get_typestore, get_types_from_idl, get_types_from_msg

            store = get_typestore(Stores.ROS2_HUMBLE)
            for s in self.schemas.values():
                name = dec.normalize_msgtype(s.name)
                if name in store.fielddefs:
                    continue
                try:
                    text = s.data.decode("utf-8")
                    if s.encoding in ("ros2msg", "ros1msg"):
                        store.register(get_types_from_msg(text, name))
                    elif s.encoding == "ros2idl":
                        sep = "=" * 80 + "\n"
                        for part in (text.split(sep)[1:] if text.startswith(sep + "IDL: ") else [text]):
                            store.register(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
                except Exception:  # noqa: BLE001 - an exotic schema only matters if its topic is used
                    pass
            self._typestore = store
        return self._typestore

    def msgtype(self, channel_id: int) -> str:
        """Normalised message type name of a channel ('' when it has no schema)."""
        ch = self.channels[channel_id]
        s = self.schemas.get(ch.schema_id)
        return dec.normalize_msgtype(s.name) if s else ""

    def _deserialize(self, channel_id: int, data: bytes, log_time: int):
        ch = self.channels[channel_id]
        mt = self.msgtype(channel_id)
        try:
            if ch.encoding == "ros1":
                return self._store().deserialize_ros1(data, mt)
            if ch.encoding != "cdr":
                raise InputError(f"{self.name}: topic {ch.topic} has message encoding {ch.encoding!r}; "
                                 "modalink reads ROS 2 CDR (and ROS 1) encoded MCAP channels")
            return self._store().deserialize_cdr(data, mt)
        except InputError:
            raise
        except Exception as exc:  # noqa: BLE001 - rosbags raises several types for bad bytes
            raise InputError(f"{self.name}: cannot deserialise {mt} on {ch.topic} at log time {log_time} ns "
                             f"({type(exc).__name__}: {exc}); the message or its schema is corrupt") from None

    # ---- chunk access ---------------------------------------------------------------------------

    def _chunk_records_start(self, c: _ChunkIdx) -> int:
        return c.offset + 9 + 8 + 8 + 8 + 4 + 4 + len(c.compression.encode()) + 8

    def _whole_chunk(self, ci: int) -> bytes:
        """Uncompressed records of chunk ``ci``, CRC-checked (last one cached)."""
        cache = self._chunk_cache
        if ci in cache:
            cache[ci] = cache.pop(ci)  # most recent last
            return cache[ci]
        c = self.chunks[ci]
        raw = self._f.pread(c.offset, c.length)
        if len(raw) != c.length or raw[0] != _OP_CHUNK:
            raise self._corrupt("MCAP chunk record missing where the index points", c.offset)
        try:
            _st, _et, usize, crc = _u("<QQQI", raw, 9)
            comp, o = _str(raw, 9 + 28)
            (rlen,) = _u("<Q", raw, o)
            data = _decompress(comp, raw[o + 8:o + 8 + rlen], usize)
        except Exception as exc:  # noqa: BLE001 - decompressor errors on corrupt bytes
            raise self._corrupt(f"undecodable MCAP chunk ({type(exc).__name__})", c.offset) from None
        if crc != 0 and zlib.crc32(data) != crc:
            raise self._corrupt("MCAP chunk CRC mismatch", c.offset)
        cache[ci] = data
        while len(cache) > _CHUNK_CACHE:  # an image pass and a cloud pass interleave: keep a few
            cache.pop(next(iter(cache)))
        return data

    def _message_indexes(self, ci: int) -> dict[int, np.ndarray]:
        """channel -> (n, 2) uint64 [log_time, offset in uncompressed records] of chunk ``ci``."""
        c = self.chunks[ci]
        if not c.msg_index_offsets:
            return {}
        start = c.offset + c.length
        buf = self._f.pread(start, c.msg_index_length)
        out = {}
        try:
            for op, off, body in _iter_records(buf):
                if op != _OP_MSG_INDEX:
                    continue
                (cid,) = _u("<H", body, 0)
                (n,) = _u("<I", body, 2)
                out[cid] = np.frombuffer(body, dtype="<u8", count=n // 8, offset=6).reshape(-1, 2)
        except (ValueError, struct.error) as exc:
            raise self._corrupt(f"unreadable MCAP message index ({exc})", start) from None
        return out

    def _parse_message(self, rec: bytes, where: int, channel_id: int | None, log_time: int | None):
        if len(rec) < _MSG_HEAD or rec[0] != _OP_MESSAGE:
            raise self._corrupt("MCAP message record missing where the index points", where)
        (ln,) = _u("<Q", rec, 1)
        cid, _seq, lt, _pt = _u("<HIQQ", rec, 9)
        if (channel_id is not None and cid != channel_id) or (log_time is not None and lt != log_time):
            raise self._corrupt("MCAP message record disagrees with its index", where)
        return cid, lt, rec[_MSG_HEAD:9 + ln]

    def _chunk_entries(self) -> list[tuple[int, dict[int, np.ndarray]]]:
        if self._entries is None:
            self._entries = [(ci, self._message_indexes(ci)) for ci in range(len(self.chunks))]
        return self._entries

    # ---- topics ---------------------------------------------------------------------------------

    def topics(self) -> list[TopicInfo]:
        """All topics with types, counts and log-time spans (from the message indexes; no message read)."""
        stats: dict[int, list] = {cid: [0, None, None] for cid in self.channels}
        if self._indexed:
            for ci, idx in self._chunk_entries():
                for cid, arr in idx.items():
                    if cid not in stats or arr.size == 0:
                        continue
                    s = stats[cid]
                    s[0] += arr.shape[0]
                    lo, hi = int(arr[:, 0].min()), int(arr[:, 0].max())
                    s[1] = lo if s[1] is None else min(s[1], lo)
                    s[2] = hi if s[2] is None else max(s[2], hi)
        else:
            stats.update({cid: list(v) for cid, v in self._stream_scan()[0].items()})
        out = []
        for cid, (n, lo, hi) in stats.items():
            ch = self.channels[cid]
            out.append(TopicInfo(topic=ch.topic, msgtype=self.msgtype(cid), count=n, first_ns=lo, last_ns=hi))
        merged: dict[str, TopicInfo] = {}
        for t in out:  # several channels may share a topic
            m = merged.get(t.topic)
            if m is None:
                merged[t.topic] = t
            else:
                firsts = [x for x in (m.first_ns, t.first_ns) if x is not None]
                lasts = [x for x in (m.last_ns, t.last_ns) if x is not None]
                merged[t.topic] = TopicInfo(t.topic, m.msgtype, m.count + t.count,
                                            min(firsts) if firsts else None, max(lasts) if lasts else None)
        return sorted(merged.values(), key=lambda t: t.topic)

    # ---- streaming fallback ---------------------------------------------------------------------

    def _stream_messages(self, want) -> Iterator[tuple[int, int, bytes | None]]:
        """(channel_id, log_time, data) for every message in file order, one chunk in memory at a time.

        ``want(channel)`` says per channel: 'data' (full payload), 'prefix' (first bytes) or None.
        """
        from mcap.exceptions import McapError
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import CRCValidationError, StreamReader

        # Each pass has its own handle, so an image pass and a cloud pass may be interleaved (zip).
        f = CountingFile(self.path, parent=self._f)
        reader = StreamReader(io.BufferedReader(_RawAdapter(f), 1 << 20), validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    self.schemas[rec.id] = _Schema(rec.id, rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    self.channels[rec.id] = _Channel(rec.id, rec.topic, rec.message_encoding, rec.schema_id)
                elif isinstance(rec, Message):
                    ch = self.channels.get(rec.channel_id)
                    if ch is None:
                        raise ValueError(f"message on unknown channel {rec.channel_id}")
                    mode = want(ch)
                    if mode == "data":
                        yield rec.channel_id, rec.log_time, rec.data
                    elif mode == "prefix":
                        yield rec.channel_id, rec.log_time, rec.data[:_PREFIX]
                    else:
                        yield rec.channel_id, rec.log_time, None
        except CRCValidationError as exc:
            raise self._corrupt(f"MCAP {type(exc.record).__name__} CRC mismatch", f.tell()) from None
        except (McapError, ValueError, struct.error, UnicodeDecodeError) as exc:
            raise self._corrupt(f"unreadable MCAP data ({type(exc).__name__}: {exc})", f.tell()) from None
        finally:
            f.close()

    def _stream_scan(self) -> tuple[dict[int, tuple[int, int, int]], list[tuple[int, int, int, bytes]]]:
        """One streaming pass for a file without a summary, kept for ``topics()`` and ``index()``.

        Returns per-channel (count, first, last) and (file position, channel, log time, bytes) of every
        light-type message (full payload) and heavy-type message (header prefix only). Memory grows with
        the light topics only (poses, tf, camera_info), never with images or clouds.
        """
        if self._scan is None:
            def want(ch):
                s = self.schemas.get(ch.schema_id)
                mt = tp.ALIASES.get(dec.normalize_msgtype(s.name), dec.normalize_msgtype(s.name)) if s else ""
                return "data" if mt in tp.LIGHT_TYPES else "prefix" if mt in tp.HEAVY_TYPES else None

            stats: dict[int, list] = {}
            kept = []
            for seq, (cid, lt, data) in enumerate(self._stream_messages(want)):
                st = stats.setdefault(cid, [0, lt, lt])
                st[0] += 1
                st[1], st[2] = min(st[1], lt), max(st[2], lt)
                if data is not None:
                    kept.append((seq, cid, lt, data))
            self._scan = ({k: tuple(v) for k, v in stats.items()}, kept)
        return self._scan

    # ---- index ----------------------------------------------------------------------------------

    def index(self, config, need_lidar: bool = True) -> DriveIndex:
        """Build the DriveIndex: light topics decoded, heavy topics stamped from a short prefix only."""
        roles = tp.select_roles(self.topics(), config, self.name, need_lidar=need_lidar)
        b = IndexBuilder(self.name, roles)
        light, heavy = b.light_topics(), b.heavy_topics()
        ordinal: dict[str, int] = {}

        def on_heavy(cid: int, lt: int, prefix: bytes, handle) -> None:
            topic = self.channels[cid].topic
            k = ordinal.get(topic, 0)
            ordinal[topic] = k + 1
            hdr = dec.parse_header_prefix(prefix, ros1=self.channels[cid].encoding == "ros1")
            stamp = hdr[0] if hdr and hdr[0] > 0 else lt
            b.add_heavy(topic, k, stamp, handle, hdr[1] if hdr else None)

        if not self._indexed:
            for seq, cid, lt, data in self._stream_scan()[1]:
                topic = self.channels[cid].topic
                if topic in light:
                    b.add_light(topic, lt, self._deserialize(cid, data, lt))
                elif topic in heavy:
                    on_heavy(cid, lt, data, ("stream", seq))
            return b.finish(self.path, self.drive_id, config, need_lidar)

        light_ids = {cid for cid, ch in self.channels.items() if ch.topic in light}
        heavy_ids = {cid for cid, ch in self.channels.items() if ch.topic in heavy}
        for ci, idx in self._chunk_entries():
            c = self.chunks[ci]
            if not idx:  # chunk without message indexes: read it whole
                data = self._whole_chunk(ci)
                for cid, lt, off, payload in self._scan_chunk(data):
                    if cid in light_ids:
                        b.add_light(self.channels[cid].topic, lt, self._deserialize(cid, payload, lt))
                    elif cid in heavy_ids:
                        on_heavy(cid, lt, payload[:_PREFIX], ("chunk", ci, off, 0))
                continue
            ents = [(int(o), int(t), cid) for cid, arr in idx.items() for t, o in arr]
            ents.sort()
            ends = [e[0] for e in ents[1:]] + [c.uncompressed_size]
            wanted = [(o, t, cid, end - o) for (o, t, cid), end in zip(ents, ends) if cid in light_ids or cid in heavy_ids]
            need = sum(sz if cid in light_ids else min(sz, _MSG_HEAD + _PREFIX) for o, t, cid, sz in wanted)
            whole = c.compression != "" or need >= _WHOLE_CHUNK_FRACTION * max(c.uncompressed_size, 1)
            data = self._whole_chunk(ci) if whole and wanted else None
            base = self._chunk_records_start(c)
            for o, t, cid, sz in wanted:
                if o + _MSG_HEAD > c.uncompressed_size:
                    raise self._corrupt("MCAP message index points outside its chunk", c.offset)
                n = sz if cid in light_ids else min(sz, _MSG_HEAD + _PREFIX)
                rec = data[o:o + n] if data is not None else self._f.pread(base + o, n)
                if cid in light_ids:
                    _c, lt, payload = self._parse_message(rec, base + o, cid, t)
                    b.add_light(self.channels[cid].topic, lt, self._deserialize(cid, payload, lt))
                else:
                    self._parse_message(rec, base + o, cid, t)
                    on_heavy(cid, t, rec[_MSG_HEAD:], ("chunk", ci, o, sz))
        return b.finish(self.path, self.drive_id, config, need_lidar)

    def _scan_chunk(self, data: bytes) -> Iterator[tuple[int, int, int, bytes]]:
        try:
            for op, off, body in _iter_records(data):
                if op == _OP_MESSAGE:
                    cid, _seq, lt, _pt = _u("<HIQQ", body, 0)
                    yield cid, lt, off, body[22:]
                elif op == _OP_SCHEMA:
                    s = _parse_schema(body)
                    self.schemas.setdefault(s.id, s)
                elif op == _OP_CHANNEL:
                    ch = _parse_channel(body)
                    self.channels.setdefault(ch.id, ch)
        except (ValueError, struct.error) as exc:
            raise InputError(f"{self.name}: unreadable records inside an MCAP chunk ({exc}): the file is corrupt; "
                             f"repair it with `mcap recover {self.name} -o fixed.mcap`") from None

    # ---- heavy reads ----------------------------------------------------------------------------

    def _read_refs(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, int, bytes]]:
        """(ref, channel_id, payload) for each ref, in file order."""
        if not refs:
            return
        if refs[0].handle[0] == "stream":
            want = {r.handle[1]: r for r in refs}
            topics = {r.topic for r in refs}
            left = len(want)
            for seq, (cid, lt, data) in enumerate(self._stream_messages(lambda ch: "data" if ch.topic in topics else None)):
                if seq in want:
                    yield want[seq], cid, data
                    left -= 1
                    if left == 0:  # stop reading once the last wanted message is out
                        return
            return
        by_chunk: dict[int, list[SensorRef]] = {}
        for r in refs:
            by_chunk.setdefault(r.handle[1], []).append(r)
        for ci in sorted(by_chunk):
            c = self.chunks[ci]
            group = sorted(by_chunk[ci], key=lambda r: r.handle[2])
            need = sum(r.handle[3] for r in group)
            base = self._chunk_records_start(c)
            whole = c.compression != "" or any(r.handle[3] == 0 for r in group) or \
                need >= _WHOLE_CHUNK_FRACTION * max(c.uncompressed_size, 1)
            data = self._whole_chunk(ci) if whole else None
            for r in group:
                _, _, o, sz = r.handle
                if data is not None:
                    (ln,) = _u("<Q", data, o + 1)
                    rec = data[o:o + 9 + ln]
                else:
                    rec = self._f.pread(base + o, sz)
                cid, _lt, payload = self._parse_message(rec, base + o, None, None)
                if self.channels[cid].topic != r.topic:
                    raise self._corrupt("MCAP message record disagrees with its index", base + o)
                yield r, cid, payload

    def read_images(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, np.ndarray]]:
        """Yield ``(ref, rgb)`` (H, W, 3) uint8 for exactly these refs, in file order."""
        for r, cid, payload in self._read_refs(refs):
            msg = self._deserialize(cid, payload, r.stamp_ns)
            if self.msgtype(cid) == tp.COMPRESSED_IMAGE:
                yield r, dec.decode_compressed_image(msg, r.topic, r.stamp_ns)
            else:
                yield r, dec.decode_image(msg, r.topic, r.stamp_ns)

    def read_clouds(self, refs: list[SensorRef]) -> Iterator[tuple[SensorRef, np.ndarray]]:
        """Yield ``(ref, xyz)`` (N, 3) float32 in the LiDAR frame; an all-NaN cloud gives a (0, 3) array."""
        for r, cid, payload in self._read_refs(refs):
            yield r, dec.decode_pointcloud2(self._deserialize(cid, payload, r.stamp_ns), r.topic, r.stamp_ns)

    def bytes_read(self) -> int:
        """Bytes read from the file so far."""
        return self._f.count

    def close(self) -> None:
        """Close the file."""
        self._chunk_cache.clear()
        self._f.close()


class _RawAdapter(io.RawIOBase):
    """Lets io.BufferedReader sit on a CountingFile (so streaming reads are counted too)."""

    def __init__(self, f: CountingFile) -> None:
        self._cf = f

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        return self._cf.readinto(b)
