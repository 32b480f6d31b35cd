"""Full check of an MCAP file (``modalink ingest --verify``): every record read, every CRC the file has
checked (each chunk's, the data section's, the summary's), every message index and chunk index checked
against the records it points at. Costs one read of the whole file and one decompression of each chunk."""
from __future__ import annotations

import io
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Chunk, ChunkIndex, DataEnd, Footer, Message, MessageIndex
from mcap.stream_reader import CRCValidationError, get_chunk_data_stream

from schemas.errors import InputError
from stages.sources.counting_file import CountingFile, RawCounting
from stages.sources.mcap_reader import MAGIC, _messages_in


@dataclass
class McapCheck:
    """What a full check of one MCAP file found (it raises on the first fault instead)."""

    records: int = 0
    chunks: int = 0
    messages: int = 0
    chunks_crc_checked: int = 0
    chunks_without_crc: int = 0
    data_crc_checked: bool = False
    summary_crc_checked: bool = False
    bytes_read: int = 0
    warnings: list[str] = field(default_factory=list)


def verify_mcap(path: Path) -> McapCheck:
    """Read and check every record of ``path``.

    Raises:
        InputError: the first fault, with the file and the offset of the record at fault.
    """
    return _Verifier(Path(path)).run()


class _Verifier:
    """One pass over the file's records; ``last_chunk`` maps record offsets of the latest chunk to
    (channel, log time), for the message indexes that follow it."""

    def __init__(self, path: Path) -> None:
        self.path, self.name = path, path.name
        self.out = McapCheck()
        self.chunk_at: set[int] = set()
        self.indexed_chunks: list[ChunkIndex] = []
        self.last_chunk: dict[int, tuple[int, int]] = {}
        self.summary_start: int | None = None
        self.summary_crc = 0  # over the summary section and the footer up to its CRC field
        self.footer: Footer | None = None

    def fault(self, what: str, offset: int) -> InputError:
        return InputError(f"{self.name}: {what} at offset {offset}: the file is corrupt; re-record it or repair "
                          f"it with `mcap recover {self.name} -o fixed.mcap`")

    def run(self) -> McapCheck:
        f = CountingFile(self.path)
        stream = ReadDataStream(io.BufferedReader(RawCounting(f), 1 << 20), calculate_crc=True)
        off = 0
        try:
            if stream.read(8) != MAGIC:
                raise self.fault("bad magic bytes", 0)
            while self.footer is None:
                off, crc_before = stream.count, stream.checksum()
                opcode, length = stream.read1(), stream.read8()
                if length > f.size:
                    raise self.fault(f"record of {length} bytes in a file of {f.size}", off)
                self._record(opcode, length, stream.read(length), off, crc_before, stream.count)
            if stream.read(8) != MAGIC:
                raise self.fault("bad end magic", stream.count - 8)
        except InputError:
            raise
        except CRCValidationError:
            raise self.fault("MCAP chunk CRC mismatch", off) from None
        except (McapError, ValueError, UnicodeDecodeError) as exc:
            raise self.fault(f"unreadable MCAP record ({type(exc).__name__}: {exc})", off) from None
        except Exception as exc:  # noqa: BLE001 - decompressors raise their own types on corrupt bytes
            raise self.fault(f"undecodable MCAP chunk ({type(exc).__name__})", off) from None
        finally:
            self.out.bytes_read = f.count
            f.close()
        return self._finish()

    def _record(self, opcode: int, length: int, raw: bytes, off: int, crc_before: int, end: int) -> None:
        out, body = self.out, ReadDataStream(io.BytesIO(raw))
        if self.summary_start is not None:
            head = bytes([opcode]) + length.to_bytes(8, "little")
            self.summary_crc = zlib.crc32(head + (raw[:16] if opcode == Opcode.FOOTER else raw), self.summary_crc)
        out.records += 1
        if opcode == Opcode.CHUNK:
            chunk = Chunk.read(body)
            data_stream, n = get_chunk_data_stream(chunk, validate_crc=True)
            self.chunk_at.add(off)
            out.chunks += 1
            out.chunks_crc_checked += bool(chunk.uncompressed_crc)
            out.chunks_without_crc += not chunk.uncompressed_crc
            self.last_chunk = {o: (m.channel_id, m.log_time) for o, m in _messages_in(data_stream.read(n))
                               if isinstance(m, Message)}
            out.messages += len(self.last_chunk)
        elif opcode == Opcode.MESSAGE_INDEX:
            mi = MessageIndex.read(body)
            for log_time, o in mi.records:
                if self.last_chunk.get(o) != (mi.channel_id, log_time):
                    raise self.fault(f"message index of channel {mi.channel_id} points at no such message "
                                     f"(log time {log_time} ns, chunk offset {o})", off)
        elif opcode == Opcode.MESSAGE:
            out.messages += 1
        elif opcode == Opcode.DATA_END:
            crc = DataEnd.read(body).data_section_crc
            if crc and crc != crc_before:
                raise self.fault("MCAP data section CRC mismatch", off)
            out.data_crc_checked = bool(crc)
            self.summary_start = end
        elif opcode == Opcode.CHUNK_INDEX:
            self.indexed_chunks.append(ChunkIndex.read(body))
        elif opcode == Opcode.FOOTER:
            self.footer = Footer.read(body)

    def _finish(self) -> McapCheck:
        out, footer = self.out, self.footer
        if footer.summary_crc and footer.summary_start:
            if footer.summary_start != self.summary_start or self.summary_crc != footer.summary_crc:
                raise self.fault("MCAP summary CRC mismatch", footer.summary_start)
            out.summary_crc_checked = True
        for ci in self.indexed_chunks:
            if ci.chunk_start_offset not in self.chunk_at:
                raise self.fault("chunk index points at no chunk", ci.chunk_start_offset)
        if out.chunks_without_crc:
            out.warnings.append(f"{out.chunks_without_crc} of {out.chunks} chunk(s) were written without a CRC: "
                                "their data could be read but not verified")
        return out
