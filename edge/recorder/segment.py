"""One MCAP segment file, and the small filesystem seam the recorder writes through.

A segment is written as ``NAME.mcap.active`` and renamed to ``NAME.mcap`` when finished. Each one
is self-contained: the header, every schema and channel of the topic table, the session metadata,
the config attachment and the latched messages (static transforms, camera calibration) are written
at its start, so any single segment opens in Foxglove on its own.

:class:`FileSystem` is the only place that touches the disk; tests inject a subclass that fails
with ENOSPC to simulate a full disk.
"""

from __future__ import annotations

import io
import itertools
import os
import shutil
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

from mcap.records import MessageIndex
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from edge import topics as T
from edge.recorder.salvage import ACTIVE_SUFFIX, finished_name, fsync_dir
from edge.recorder.schemas import schema_data

COMPRESSION: dict[str, CompressionType] = {
    "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE,
}
PROFILE = ""  # protobuf channels need no ROS profile
LIBRARY = "kinefuse-recorder"
#: MCAP Message record (spec: opcode 0x05, u64 record length, u16 channel_id, u32 sequence,
#: u64 log_time, u64 publish_time, then the message bytes)
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_MESSAGE_OPCODE = 0x05
_MESSAGE_FIXED = 22  # bytes of the fields before the data


class FileSystem:
    """Disk operations used by the recorder (override in tests to inject failures)."""

    def open_write(self, path: Path) -> IO[bytes]:
        return open(path, "xb", buffering=256 * 1024)

    def fsync(self, f: IO[bytes]) -> None:
        os.fsync(f.fileno())

    def rename(self, src: Path, dst: Path) -> None:
        os.replace(src, dst)
        self.sync_dir(dst.parent)  # make the rename itself durable

    def sync_dir(self, directory: Path) -> None:
        """fsync a directory so a created or renamed entry survives a power cut."""
        fsync_dir(directory)

    def reserve(self, path: Path, nbytes: int) -> None:
        """Allocate ``nbytes`` on disk at ``path`` (released later to make room)."""
        with open(path, "wb") as f:
            try:
                os.posix_fallocate(f.fileno(), 0, nbytes)
            except OSError:
                f.write(b"\0" * nbytes)  # file systems without fallocate
                f.flush()
            os.fsync(f.fileno())

    def remove(self, path: Path) -> None:
        os.remove(path)

    def free_bytes(self, directory: Path) -> int:
        return shutil.disk_usage(directory).free

    def size(self, path: Path) -> int:
        return path.stat().st_size


class SegmentWriter:
    """An open ``.mcap.active`` segment. Not thread-safe: only the writer thread uses it.

    Raises OSError from any write (the recorder turns that into its full-disk handling).
    """

    def __init__(self, path_active: Path, fs: FileSystem, *, chunk_size: int, compression: str,
                 t_open_ns: int) -> None:
        if not str(path_active).endswith(ACTIVE_SUFFIX):
            raise ValueError(f"segment path must end in {ACTIVE_SUFFIX}: {path_active}")
        self.path = path_active
        self.t_open_ns = t_open_ns
        self._fs = fs
        self._file = fs.open_write(path_active)
        fs.sync_dir(path_active.parent)  # the new .active entry itself must survive a power cut
        # data-section CRC on: `log info --check` can then verify every byte before DataEnd
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=COMPRESSION[compression], enable_data_crcs=True)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.counts: dict[int, int] = {}  # channel id -> messages handed to the writer
        self.closed = False
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._fast = _FastMessages.attach(self._writer)

    # -- set-up records
    def channel(self, topic: str) -> int:
        """Channel id of ``topic``, registering it (and its schema) from the topic table."""
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        spec = T.lookup(topic)
        sid = self._schemas.get(spec.schema)
        if sid is None:
            sid = self._writer.register_schema(name=spec.schema, encoding=SchemaEncoding.Protobuf,
                                               data=schema_data(spec.schema))
            self._schemas[spec.schema] = sid
        cid = self._writer.register_channel(topic=topic, message_encoding=MessageEncoding.Protobuf,
                                            schema_id=sid,
                                            metadata={"expected_rate_hz": f"{spec.rate_hz:g}"})
        self._channels[topic] = cid
        self.counts[cid] = 0
        return cid

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        self._writer.add_metadata(name, dict(data))

    def attachment(self, name: str, media_type: str, data: bytes, log_time: int) -> None:
        self._writer.add_attachment(create_time=log_time, log_time=log_time, name=name,
                                    media_type=media_type, data=data)

    # -- data
    def add(self, channel_id: int, log_time: int, publish_time: int, data: bytes,
            sequence: int = 0) -> None:
        if self._fast is not None:
            self._fast.add(channel_id, log_time, publish_time, data, sequence & 0xFFFFFFFF)
        else:
            self._writer.add_message(channel_id=channel_id, log_time=log_time, data=data,
                                     publish_time=publish_time, sequence=sequence & 0xFFFFFFFF)
        self.messages += 1
        self.counts[channel_id] += 1

    def write(self, topic: str, msg: Any, log_time: int, publish_time: int,
              sequence: int = 0) -> None:
        self.add(self.channel(topic), log_time, publish_time, msg.SerializeToString(), sequence)

    def topic_counts(self) -> dict[str, int]:
        """Messages handed to the writer per topic (flushed or not)."""
        return {t: self.counts[c] for t, c in self._channels.items()}

    @property
    def size(self) -> int:
        """Bytes handed to the file so far (the chunk in progress is not counted)."""
        return int(self._file.tell())

    def flush(self, fsync: bool = True) -> None:
        """Close the chunk in progress, write it out and (by default) fsync: what is flushed
        survives a power cut."""
        self._writer.flush()
        if fsync:
            self._fs.fsync(self._file)

    def finish(self) -> Path:
        """Write the summary, fsync, close and rename to the finished name; returns that name."""
        self._writer.finish()
        self._file.flush()
        self._fs.fsync(self._file)
        self._file.close()
        self.closed = True
        final = finished_name(self.path)
        self._fs.rename(self.path, final)
        return final

    def abandon(self) -> None:
        """Close the file without finishing it (after a write error); it stays ``.active``."""
        self.closed = True
        try:
            self._file.close()
        except OSError:
            pass


class _FastMessageIndex(MessageIndex):
    """A chunk's message index that writes its (log time, offset) entries in one struct.pack:
    the same record bytes as :meth:`mcap.records.MessageIndex.write` (opcode, channel id,
    entries length, then each entry's two little-endian u64), which packs and writes each
    u64 on its own (two calls a message, ~2 us a message at the chunk's end here)."""

    def write(self, stream: Any) -> None:
        from mcap.opcode import Opcode

        recs = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write(struct.pack("<HI", self.channel_id, len(recs) * 16))
        if recs:
            stream.write(struct.pack(f"<{2 * len(recs)}Q", *itertools.chain.from_iterable(recs)))
        stream.finish_record()


class _FastMessages:
    """The ``mcap`` Writer's add_message for chunked files, in one struct.pack: the same bytes,
    statistics, chunk message indexes and chunk boundaries (a test writes one file each way and
    compares them byte for byte), at a fraction of the cost (the public path builds a Message
    object and packs each field separately with a seek back for the length, ~4 us a message,
    the recorder's largest per-sample cost after the protobuf encoding).

    It works on the Writer's private state, so :meth:`attach` only returns one when that state
    looks exactly as expected (chunking on, the statistics and chunk builder present);
    otherwise the segment uses the public ``add_message``.
    """

    __slots__ = ("_stats", "_chunks", "_chunk_size", "_finalize")

    def __init__(self, stats: Any, chunks: Any, chunk_size: int, finalize: Any) -> None:
        self._stats = stats
        self._chunks = chunks
        self._chunk_size = chunk_size
        self._finalize = finalize

    @classmethod
    def attach(cls, writer: Writer) -> _FastMessages | None:
        stats = getattr(writer, "_Writer__statistics", None)
        chunks = getattr(writer, "_Writer__chunk_builder", None)
        size = getattr(writer, "_Writer__chunk_size", None)
        finalize = getattr(writer, "_Writer__finalize_chunk", None)
        rw = getattr(chunks, "record_writer", None)
        if (stats is None or chunks is None or not isinstance(size, int) or finalize is None
                or not isinstance(getattr(rw, "_buffer", None), io.BytesIO)
                or not all(hasattr(stats, k) for k in (
                    "message_count", "message_start_time", "message_end_time",
                    "channel_message_counts"))
                or not all(hasattr(chunks, k) for k in (
                    "num_messages", "message_start_time", "message_end_time",
                    "message_indices"))):
            return None
        return cls(stats, chunks, size, finalize)

    def add(self, channel_id: int, log_time: int, publish_time: int, data: bytes,
            sequence: int) -> None:
        st = self._stats
        if st.message_count == 0:
            st.message_start_time = log_time
        elif log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        cb = self._chunks
        if cb.num_messages == 0:
            cb.message_start_time = log_time
        elif log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _FastMessageIndex(channel_id=channel_id,
                                                                       records=[])
        buf = cb.record_writer._buffer  # replaced by a fresh one at every chunk end
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEADER.pack(_MESSAGE_OPCODE, _MESSAGE_FIXED + len(data), channel_id,
                                       sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > self._chunk_size:
            self._finalize()
