"""Scan an MCAP file record by record and salvage an interrupted one in place.

A segment cut by a power failure or ``kill -9`` ends somewhere inside a record. The data section
before that point is a sequence of complete records (MCAP spec: opcode u8, length u64, body), so
:func:`scan` walks it, checks every chunk (length inside the file, decompressible, CRC of the
uncompressed data), stops at the first record that is incomplete or damaged, and collects what a
summary needs. :func:`salvage` then truncates the file after the last good record, writes message
indexes for the last chunk when they were cut off, and appends DataEnd, the summary (schemas,
channels, statistics, chunk/attachment/metadata indexes, summary offsets), the footer and the
closing magic, so every complete chunk is readable again by any MCAP reader.

Nothing here reads a clock; the only I/O is the file being scanned or repaired.
"""

from __future__ import annotations

import io
import mmap
import os
import struct
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import lz4.frame
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from edge.recorder.errors import SalvageError

MAGIC = b"\x89MCAP0\r\n"
ACTIVE_SUFFIX = ".active"
_REC = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time


@dataclass
class _ChunkInfo:
    index: ChunkIndex
    end: int  # offset just after the chunk record
    indexes_end: int  # offset after its message index records (== end when there were none)
    msg_index: dict[int, list[tuple[int, int]]]  # rebuilt: channel -> [(log_time, offset)]
    complete_indexes: bool = False


@dataclass
class ScanReport:
    """What :func:`scan` found. Offsets are bytes from the start of the file."""

    path: Path
    size: int
    valid_end: int = 0
    finished: bool = False  # the file already has DataEnd, summary and footer
    stop_reason: str = ""
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[_ChunkInfo] = field(default_factory=list)
    attachment_indexes: list[AttachmentIndex] = field(default_factory=list)
    metadata_indexes: list[MetadataIndex] = field(default_factory=list)
    channel_counts: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    message_start_time: int = 0
    message_end_time: int = 0
    chunk_crc_errors: int = 0

    def channel_counts_for(self, chunk: _ChunkInfo, topic: str) -> int:
        """Messages of ``topic`` inside one scanned chunk."""
        ids = [i for i, c in self.channels.items() if c.topic == topic]
        return sum(len(chunk.msg_index.get(i, ())) for i in ids)

    @property
    def message_count(self) -> int:
        return sum(self.channel_counts.values())

    @property
    def lost_bytes(self) -> int:
        return 0 if self.finished else self.size - self.valid_end


@dataclass(frozen=True, slots=True)
class SalvageResult:
    """Outcome of :func:`salvage`: where the valid file is and how much was kept or lost."""

    path: Path
    messages: int
    chunks: int
    kept_bytes: int
    lost_bytes: int
    already_finished: bool
    stop_reason: str
    topic_counts: dict[str, int]


def _parse_chunk_records(data: bytes, rep: ScanReport,
                         msg_index: dict[int, list[tuple[int, int]]]) -> tuple[int, int, int]:
    """Walk the records inside an uncompressed chunk; returns (n_messages, t_min, t_max)."""
    pos, n, t_min, t_max = 0, 0, 0, 0
    end = len(data)
    while pos < end:
        if pos + 9 > end:
            raise ValueError("truncated record inside chunk")
        op, ln = _REC.unpack_from(data, pos)
        body = pos + 9
        if body + ln > end:
            raise ValueError("record overruns chunk")
        if op == Opcode.MESSAGE:
            ch, _seq, lt, _pt = _MSG_HEAD.unpack_from(data, body)
            msg_index.setdefault(ch, []).append((lt, pos))
            rep.channel_counts[ch] += 1
            t_min = lt if n == 0 else min(t_min, lt)
            t_max = max(t_max, lt)
            n += 1
        elif op == Opcode.SCHEMA:
            s = Schema.read(ReadDataStream(io.BytesIO(data[body:body + ln])))
            rep.schemas[s.id] = s
        elif op == Opcode.CHANNEL:
            c = Channel.read(ReadDataStream(io.BytesIO(data[body:body + ln])))
            rep.channels[c.id] = c
        pos = body + ln
    return n, t_min, t_max


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "":
        return chunk.data
    if chunk.compression == "lz4":
        out: bytes = lz4.frame.decompress(chunk.data)
        return out
    if chunk.compression == "zstd":
        import zstandard

        out = zstandard.ZstdDecompressor().decompress(chunk.data,
                                                      max_output_size=chunk.uncompressed_size)
        return bytes(out)
    raise ValueError(f"unknown chunk compression {chunk.compression!r}")


def scan(path: str | os.PathLike[str]) -> ScanReport:
    """Read ``path`` record by record and report the last good offset and the summary contents.

    Raises SalvageError when the file is not MCAP at all (bad or missing magic).
    """
    p = Path(path)
    with open(p, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        # mmap: a 512 MiB segment is scanned without being read into memory at once.
        buf: bytes | mmap.mmap = (mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size
                                  else b"")
    try:
        return _scan(p, buf)
    finally:
        if isinstance(buf, mmap.mmap):
            buf.close()


def _scan(p: Path, buf: bytes | mmap.mmap) -> ScanReport:
    rep = ScanReport(path=p, size=len(buf))
    have_time = False
    if len(buf) < len(MAGIC) or buf[: len(MAGIC)] != MAGIC:
        raise SalvageError(f"{p}: not an MCAP file (missing magic); nothing to salvage")
    pos = len(MAGIC)
    rep.valid_end = pos
    while True:
        if pos + 9 > len(buf):
            rep.stop_reason = "end of file" if pos == len(buf) else "truncated record header"
            break
        op, ln = _REC.unpack_from(buf, pos)
        body = pos + 9
        if body + ln > len(buf):
            rep.stop_reason = f"truncated record (opcode 0x{op:02x}) at offset {pos}"
            break
        try:
            stream = ReadDataStream(io.BytesIO(buf[body:body + ln]))
            if op == Opcode.HEADER:
                rep.header = Header.read(stream)
            elif op == Opcode.CHUNK:
                chunk = Chunk.read(stream)
                data = _decompress(chunk)
                if len(data) != chunk.uncompressed_size:
                    raise ValueError("uncompressed size mismatch")
                if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
                    rep.chunk_crc_errors += 1
                    raise ValueError("chunk CRC mismatch")
                msg_index: dict[int, list[tuple[int, int]]] = {}
                n, t0, t1 = _parse_chunk_records(data, rep, msg_index)
                if n:
                    rep.message_start_time = min(rep.message_start_time, t0) if have_time else t0
                    rep.message_end_time = max(rep.message_end_time, t1)
                    have_time = True
                ci = ChunkIndex(message_start_time=chunk.message_start_time,
                                message_end_time=chunk.message_end_time, chunk_start_offset=pos,
                                chunk_length=9 + ln, message_index_offsets={},
                                message_index_length=0, compression=chunk.compression,
                                compressed_size=len(chunk.data),
                                uncompressed_size=chunk.uncompressed_size)
                rep.chunks.append(_ChunkInfo(ci, body + ln, body + ln, msg_index,
                                             complete_indexes=not msg_index))
            elif op == Opcode.MESSAGE_INDEX:
                mi = MessageIndex.read(stream)
                if not rep.chunks:
                    raise ValueError("message index before any chunk")
                last = rep.chunks[-1]
                last.index.message_index_offsets[mi.channel_id] = pos
                last.indexes_end = body + ln
                last.index.message_index_length = last.indexes_end - last.end
                last.complete_indexes = set(last.index.message_index_offsets) == set(last.msg_index)
            elif op == Opcode.METADATA:
                md = Metadata.read(stream)
                rep.metadata_indexes.append(MetadataIndex(offset=pos, length=9 + ln, name=md.name))
            elif op == Opcode.ATTACHMENT:
                at = Attachment.read(stream)
                rep.attachment_indexes.append(AttachmentIndex(
                    offset=pos, length=9 + ln, create_time=at.create_time, log_time=at.log_time,
                    data_size=len(at.data), name=at.name, media_type=at.media_type))
            elif op == Opcode.SCHEMA:
                s = Schema.read(stream)
                rep.schemas[s.id] = s
            elif op == Opcode.CHANNEL:
                c = Channel.read(stream)
                rep.channels[c.id] = c
            elif op == Opcode.DATA_END:
                rep.valid_end = pos
                rep.finished = _has_footer(buf)
                rep.stop_reason = "finished file" if rep.finished else "data end without footer"
                return rep
            elif op == Opcode.FOOTER:
                rep.stop_reason = "footer without data end"
                break
            elif op == 0 or op > Opcode.DATA_END:
                raise ValueError(f"invalid opcode 0x{op:02x}")
        except Exception as exc:  # any parse failure ends the good prefix
            rep.stop_reason = f"bad record (opcode 0x{op:02x}) at offset {pos}: {exc}"
            break
        pos = body + ln
        rep.valid_end = pos
    return rep


def _has_footer(buf: bytes | mmap.mmap) -> bool:
    if len(buf) < len(MAGIC) * 2 + 9 + 20 or buf[-len(MAGIC):] != MAGIC:
        return False
    op, ln = _REC.unpack_from(buf, len(buf) - len(MAGIC) - 9 - 20)
    return bool(op == Opcode.FOOTER and ln == 20)


def write_summary(out: IO[bytes], start: int, rep: ScanReport) -> int:
    """Write DataEnd, summary, footer and magic at offset ``start`` of ``out``; returns file end.

    ``out`` must be positioned at ``start``. Mirrors the layout of ``mcap.writer.Writer.finish``.
    """
    w = out.write
    rb = RecordBuilder()
    DataEnd(0).write(rb)
    data_end = rb.end()
    w(data_end)
    summary_start = start + len(data_end)
    sb = RecordBuilder()
    offsets: list[SummaryOffset] = []

    def group(opcode: int, records: list) -> None:  # type: ignore[type-arg]
        g0 = sb.count
        for r in records:
            r.write(sb)
        if records:
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + g0,
                                         group_length=sb.count - g0))

    counts = {ch: n for ch, n in rep.channel_counts.items() if n}
    stats = Statistics(
        message_count=sum(counts.values()), schema_count=len(rep.schemas),
        channel_count=len(rep.channels), attachment_count=len(rep.attachment_indexes),
        metadata_count=len(rep.metadata_indexes), chunk_count=len(rep.chunks),
        message_start_time=rep.message_start_time, message_end_time=rep.message_end_time,
        channel_message_counts=counts,
    )
    group(Opcode.SCHEMA, list(rep.schemas.values()))
    group(Opcode.CHANNEL, list(rep.channels.values()))
    group(Opcode.STATISTICS, [stats])
    group(Opcode.CHUNK_INDEX, [c.index for c in rep.chunks])
    group(Opcode.ATTACHMENT_INDEX, rep.attachment_indexes)
    group(Opcode.METADATA_INDEX, rep.metadata_indexes)
    offset_start = summary_start + sb.count
    for o in offsets:
        o.write(sb)
    summary = sb.end()
    crc = zlib.crc32(summary)
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), crc)
    w(summary)
    Footer(summary_start=summary_start, summary_offset_start=offset_start,
           summary_crc=crc).write(rb)
    footer = rb.end()
    w(footer)
    w(MAGIC)
    return summary_start + len(summary) + len(footer) + len(MAGIC)


def _message_index_bytes(ci: _ChunkInfo, at: int) -> bytes:
    """MessageIndex records for chunk ``ci`` written at offset ``at``; fills its ChunkIndex."""
    rb = RecordBuilder()
    ci.index.message_index_offsets = {}
    for ch, recs in ci.msg_index.items():
        ci.index.message_index_offsets[ch] = at + rb.count
        MessageIndex(channel_id=ch, records=recs).write(rb)
    ci.index.message_index_length = rb.count
    return bytes(rb.end())


def finished_name(path: Path) -> Path:
    """``X.mcap.active`` -> ``X.mcap`` (other names unchanged)."""
    s = str(path)
    return Path(s[: -len(ACTIVE_SUFFIX)]) if s.endswith(ACTIVE_SUFFIX) else path


def salvage(path: str | os.PathLike[str], *, rename: bool = True) -> SalvageResult:
    """Make an interrupted MCAP file valid in place, keeping every complete chunk.

    The file is truncated after its last good record, message indexes are rebuilt for a last
    chunk whose indexes were cut off, and a summary is appended; the file is fsynced and, when
    ``rename`` and the name ends in ``.active``, renamed to the finished name. A file that is
    already finished is only renamed. Raises SalvageError when the file is not MCAP or holds no
    header; OSError when the file cannot be written (for example a full disk).
    """
    p = Path(path)
    rep = scan(p)
    if rep.header is None:
        raise SalvageError(f"{p}: no complete MCAP header ({rep.stop_reason}); nothing to salvage")
    if not rep.finished:
        # Chunks are only kept with complete message indexes, or indexes we rebuild; a last chunk
        # whose index records were cut off gets new ones written right after it.
        cut = rep.valid_end
        tail = b""
        if rep.chunks and not rep.chunks[-1].complete_indexes:
            last = rep.chunks[-1]
            cut = last.end
            tail = _message_index_bytes(last, cut)
        with open(p, "r+b") as f:
            f.truncate(cut)
            f.seek(cut)
            if tail:
                f.write(tail)
            end = write_summary(f, cut + len(tail), rep)
            f.truncate(end)
            f.flush()
            os.fsync(f.fileno())
    target = finished_name(p) if rename else p
    if target != p:
        os.replace(p, target)
        fsync_dir(target.parent)
    return SalvageResult(path=target, messages=rep.message_count, chunks=len(rep.chunks),
                         kept_bytes=rep.valid_end, lost_bytes=rep.lost_bytes,
                         already_finished=rep.finished, stop_reason=rep.stop_reason,
                         topic_counts={c.topic: rep.channel_counts.get(i, 0)
                                       for i, c in rep.channels.items()})


def fsync_dir(d: Path) -> None:
    """fsync a directory so a created or renamed entry survives a power cut (best effort)."""
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
