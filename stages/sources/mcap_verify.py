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
    path = Path(path)
    name = path.name
    f = CountingFile(path)
    out = McapCheck()

    def fault(what: str, offset: int) -> InputError:
        return InputError(f"{name}: {what} at offset {offset}: the file is corrupt; re-record it or repair it "
                          f"with `mcap recover {name} -o fixed.mcap`")

    stream = ReadDataStream(io.BufferedReader(RawCounting(f), 1 << 20), calculate_crc=True)
    chunk_at: set[int] = set()
    indexed_chunks: list[ChunkIndex] = []
    last_chunk: dict[int, tuple[int, int]] = {}  # record offset -> (channel, log time) of the last chunk
    summary_start = None
    summary_crc = 0  # over the summary section and the footer up to its CRC field
    off = 0
    try:
        if stream.read(8) != MAGIC:
            raise fault("bad magic bytes", 0)
        while True:
            off = stream.count
            crc_before = stream.checksum()
            opcode, length = stream.read1(), stream.read8()
            if length > f.size:
                raise fault(f"record of {length} bytes in a file of {f.size}", off)
            raw = stream.read(length)
            body = ReadDataStream(io.BytesIO(raw))
            if summary_start is not None:
                head = bytes([opcode]) + length.to_bytes(8, "little")
                summary_crc = zlib.crc32(head + (raw[:16] if opcode == Opcode.FOOTER else raw), summary_crc)
            out.records += 1
            if opcode == Opcode.CHUNK:
                chunk = Chunk.read(body)
                data_stream, n = get_chunk_data_stream(chunk, validate_crc=True)
                data = data_stream.read(n)
                out.chunks += 1
                chunk_at.add(off)
                if chunk.uncompressed_crc:
                    out.chunks_crc_checked += 1
                else:
                    out.chunks_without_crc += 1
                last_chunk = {o: (m.channel_id, m.log_time) for o, m in _messages_in(data) if isinstance(m, Message)}
                out.messages += len(last_chunk)
            elif opcode == Opcode.MESSAGE_INDEX:
                mi = MessageIndex.read(body)
                for log_time, o in mi.records:
                    if last_chunk.get(o) != (mi.channel_id, log_time):
                        raise fault(f"message index of channel {mi.channel_id} points at no such message "
                                    f"(log time {log_time} ns, chunk offset {o})", off)
            elif opcode == Opcode.MESSAGE:
                out.messages += 1
            elif opcode == Opcode.DATA_END:
                crc = DataEnd.read(body).data_section_crc
                if crc and crc != crc_before:
                    raise fault("MCAP data section CRC mismatch", off)
                out.data_crc_checked = bool(crc)
                summary_start = stream.count
            elif opcode == Opcode.CHUNK_INDEX:
                indexed_chunks.append(ChunkIndex.read(body))
            elif opcode == Opcode.FOOTER:
                footer = Footer.read(body)
                break
        if stream.read(8) != MAGIC:
            raise fault("bad end magic", stream.count - 8)
    except CRCValidationError:
        raise fault("MCAP chunk CRC mismatch", off) from None
    except (McapError, ValueError, UnicodeDecodeError) as exc:
        raise fault(f"unreadable MCAP record ({type(exc).__name__}: {exc})", off) from None
    except Exception as exc:  # noqa: BLE001 - decompressors raise their own types on corrupt bytes
        raise fault(f"undecodable MCAP chunk ({type(exc).__name__})", off) from None
    finally:
        out.bytes_read = f.count
        f.close()
    if footer.summary_crc and footer.summary_start:
        if footer.summary_start != summary_start or summary_crc != footer.summary_crc:
            raise fault("MCAP summary CRC mismatch", footer.summary_start)
        out.summary_crc_checked = True
    for ci in indexed_chunks:
        if ci.chunk_start_offset not in chunk_at:
            raise fault("chunk index points at no chunk", ci.chunk_start_offset)
    if out.chunks_without_crc:
        out.warnings.append(f"{out.chunks_without_crc} of {out.chunks} chunk(s) were written without a CRC: "
                            "their data could be read but not verified")
    return out
