"""The index pass of an indexed MCAP file: which chunks are read whole, and how each image and cloud is
stamped without reading it (see ``stages.sources.mcap_reader`` for the rules and what is verified)."""
from __future__ import annotations

import struct
from dataclasses import dataclass

from mcap.opcode import Opcode
from mcap.records import Channel, Message, Schema

from stages.sources.assemble import IndexBuilder
from stages.sources.mcap_reader import _MSG_HEAD, _PREFIX, ChunkMessage, McapDriveLog


@dataclass
class _Heavy:
    topic: str
    ci: int
    offset: int
    log_time: int
    stamp_ns: int | None  # None: not read; stamped from the log time and the topic's offset
    frame_id: str | None = None
    estimated: bool = False  # stamp_ns = log time - the topic's offset, to be confirmed when read


class IndexPass:
    """Feeds an IndexBuilder from an indexed MCAP file, reading as few chunks as the layout allows."""

    def __init__(self, log: McapDriveLog, builder: IndexBuilder, heavy_stamps: str = "auto") -> None:
        self.log, self.b = log, builder
        self.heavy_stamps = heavy_stamps
        names = {cid: ch.topic for cid, ch in log.channels.items()}
        light, heavy = builder.light_topics(), builder.heavy_topics()
        self.info_ids = {c for c, t in names.items() if t == builder.roles.camera_info}
        self.light_ids = {c for c, t in names.items() if t in light} - self.info_ids
        self.heavy_ids = {c for c, t in names.items() if t in heavy}
        self.heavy: list[_Heavy] = []
        self.light: list[tuple[int, int, str, object]] = []  # (log time, file position, topic, decoded message)
        self.first_info: tuple[int, int] | None = None  # (log time, chunk) of the first camera_info
        self.infos: list[tuple[int, int, int, int]] = []  # (log time, chunk, offset, channel) of every camera_info
        self.keep: set[int] = set()  # chunks read here and kept for the keyframe reads

    def run(self) -> None:
        """Read what the index needs and feed the builder (light messages decoded, heavy ones stamped)."""
        log = self.log
        idxs = log._message_indexes()
        whole = self._chunks_read_whole(idxs)
        for ci, idx in enumerate(idxs):
            if ci in whole:
                self._harvest(ci, whole[ci])
            else:
                self._stamp_unread(ci, idx)
        self._calibrated_info()
        self._fill_estimates()
        # MCAP's order is log time, not file position: a writer may put messages out of log-time order
        # (the spec allows it; readers sort). Each stream reaches the builder in log-time order, ties in
        # file order, so the stamp rule (stamp_order.py) judges the clock, not where the writer put it.
        for log_time, _, topic, msg in sorted(self.light, key=lambda m: (m[0], m[1])):
            self.b.add_light(topic, log_time, msg)
        ordinal: dict[str, int] = {}
        for h in sorted(self.heavy, key=lambda h: (h.log_time, h.ci, h.offset)):
            k = ordinal[h.topic] = ordinal.get(h.topic, -1) + 1
            self.b.add_heavy(h.topic, k, h.stamp_ns, ChunkMessage(h.ci, h.offset, h.log_time, h.estimated), h.frame_id)

    def _chunks_read_whole(self, idxs) -> dict[int, tuple[str, int]]:
        """Chunk -> (topic, log time) of the used message it is read for."""
        log = self.log
        whole: dict[int, tuple[str, int]] = {}
        first_heavy: dict[str, tuple[int, int]] = {}  # topic -> (chunk, log time) of its first message
        last_heavy: dict[str, tuple[int, int]] = {}
        for ci, idx in enumerate(idxs):
            if not idx:  # no message index: only reading it tells what it holds
                whole[ci] = ("(chunk without message index)", log.chunks[ci].message_start_time)
                continue
            for cid, ents in idx.items():
                if not ents:
                    continue
                topic = log.channels[cid].topic if cid in log.channels else ""
                if cid in self.light_ids:
                    whole.setdefault(ci, (topic, ents[0][0]))
                elif cid in self.info_ids:
                    self.infos.extend((t, ci, off, cid) for t, off in ents)
                    if self.first_info is None or ents[0][0] < self.first_info[0]:
                        self.first_info = (ents[0][0], ci)
                elif cid in self.heavy_ids:
                    first_heavy.setdefault(topic, (ci, ents[0][0]))
                    last_heavy[topic] = (ci, ents[-1][0])
                    if log.chunks[ci].compression and self.heavy_stamps == "header":
                        whole.setdefault(ci, (topic, ents[0][0]))
        if self.first_info is not None:
            whole.setdefault(self.first_info[1], (self.log.channels[next(iter(self.info_ids))].topic,
                                                  self.first_info[0]))
        for topic, (ci, log_time) in first_heavy.items():
            if log.chunks[ci].compression:
                # The first and last chunk of each heavy topic: its frame_id, and its log-time-to-stamp
                # offset at both ends of the log (a drifting offset then stamps the topic from headers).
                whole.setdefault(ci, (topic, log_time))
                whole.setdefault(last_heavy[topic][0], (topic, last_heavy[topic][1]))
                self.keep |= {ci, last_heavy[topic][0]}
        return whole

    def _harvest(self, ci: int, why: tuple[str, int]) -> None:
        """Read chunk ``ci`` whole (CRC-checked): decode its used light messages, stamp its heavy ones."""
        log = self.log
        data = log._chunk(ci, *why)
        if ci in self.keep:
            log._cache[ci] = data  # the first (and often the last) frame is a keyframe: read its chunk once
        for off, rec in self.log.chunk_records(ci, data):
            if isinstance(rec, (Schema, Channel)):
                (log.schemas if isinstance(rec, Schema) else log.channels).setdefault(rec.id, rec)
                continue
            cid = rec.channel_id
            if cid in self.light_ids or (cid in self.info_ids and self.first_info
                                         and (rec.log_time, ci) == self.first_info):
                self.light.append((rec.log_time, len(self.light), log.channels[cid].topic,
                                   log._deserialize(cid, rec.data, rec.log_time)))
            elif cid in self.heavy_ids:
                self.heavy.append(self._from_prefix(cid, ci, off, rec.log_time, rec.data))

    def _calibrated_info(self) -> None:
        """Only the first camera_info is read with its chunk; one without usable intrinsics (a driver
        before its calibration loads) has the next ones read, one at a time, until one is calibrated."""
        from stages.sources.assemble import camera_info_is_calibrated

        topic = self.b.roles.camera_info
        decoded = [m for _, _, t, m in self.light if t == topic]
        if not decoded or camera_info_is_calibrated(decoded[0]):
            return
        log = self.log
        for log_time, ci, off, cid in sorted(self.infos)[1:]:
            msg = log._deserialize(cid, log._record(log._chunk(ci, topic, log_time), off, ci).data, log_time)
            self.light.append((log_time, len(self.light), topic, msg))
            if camera_info_is_calibrated(msg):
                return

    def _from_prefix(self, cid: int, ci: int, off: int, log_time: int, data: bytes) -> _Heavy:
        """A heavy message stamped from its data (whole, or the prefix of an unread chunk)."""
        stamp, frame = self.log.heavy_stamp(cid, data, log_time)
        return _Heavy(self.log.channels[cid].topic, ci, off, log_time, stamp, frame)

    def _stamp_unread(self, ci: int, idx: dict[int, list[tuple[int, int]]]) -> None:
        """Heavy messages of a chunk not read whole: header prefix (uncompressed) or log time only."""
        log = self.log
        c = log.chunks[ci]
        base = c.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + len(c.compression.encode()) + 8
        for cid, ents in idx.items():
            if cid not in self.heavy_ids:
                continue
            for log_time, off in ents:
                if off + _MSG_HEAD > c.uncompressed_size:
                    raise log._corrupt("MCAP message index points outside its chunk", c.chunk_start_offset)
                if c.compression:
                    self.heavy.append(_Heavy(log.channels[cid].topic, ci, off, log_time, None))
                    continue
                rec = log._f.pread(base + off, _MSG_HEAD + _PREFIX)
                if len(rec) < _MSG_HEAD or rec[0] != Opcode.MESSAGE or \
                        struct.unpack_from("<HIQ", rec, 9)[::2] != (cid, log_time):
                    raise log._corrupt("MCAP message record disagrees with its index", base + off)
                self.heavy.append(self._from_prefix(cid, ci, off, log_time, rec[_MSG_HEAD:]))

    def _fill_estimates(self) -> None:
        """Stamp unread messages from log time minus their topic's offset, where that offset is constant
        over every message whose header was read; otherwise read their chunks for the headers."""
        offsets: dict[str, set[int]] = {}
        for h in self.heavy:
            if h.stamp_ns is not None:
                offsets.setdefault(h.topic, set()).add(h.log_time - h.stamp_ns)
        unread = [h for h in self.heavy if h.stamp_ns is None]
        irregular = sorted({h.ci for h in unread if len(offsets.get(h.topic, ())) != 1})
        for h in unread:
            if len(offsets.get(h.topic, ())) == 1:
                h.stamp_ns = h.log_time - next(iter(offsets[h.topic]))
                h.estimated = True
        if irregular:
            self.heavy = [h for h in self.heavy if h.ci not in irregular]
            idxs = self.log._message_indexes()
            for ci in irregular:
                data = self.log._chunk(ci, self.log.channels[min(c for c in self.heavy_ids if c in idxs[ci])].topic,
                                       self.log.chunks[ci].message_start_time)
                for off, rec in self.log.chunk_records(ci, data):
                    if isinstance(rec, Message) and rec.channel_id in self.heavy_ids:
                        self.heavy.append(self._from_prefix(rec.channel_id, ci, off, rec.log_time, rec.data))
