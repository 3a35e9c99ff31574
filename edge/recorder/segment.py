"""One MCAP segment file, and the small filesystem seam the recorder writes through.

A segment is written as ``NAME.mcap.active`` and renamed to ``NAME.mcap`` when finished. Each one
is self-contained: the header, every schema and channel of the topic table, the session metadata,
the config attachment and the latched messages (static transforms, camera calibration) are written
at its start, so any single segment opens in Foxglove on its own.

:class:`FileSystem` is the only place that touches the disk; tests inject a subclass that fails
with ENOSPC to simulate a full disk.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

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
