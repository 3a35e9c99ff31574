"""Reading our logs back: files of a session, messages in time order, session metadata.

A "log" is one ``.mcap`` file or a directory of segments (all ``*.mcap`` in it, in name order,
which is time order because names carry the session start and the segment index).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from edge.clock import SyncExchange
from edge.recorder.errors import LogFormatError
from edge.recorder.salvage import ACTIVE_SUFFIX


@dataclass(frozen=True, slots=True)
class LogMessage:
    """One message as stored: times are UTC nanoseconds (log = receive, publish = sample)."""

    topic: str
    schema: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


def log_files(path: str | Path) -> list[Path]:
    """The segment files of a log. Raises LogFormatError when there are none."""
    p = Path(path)
    if p.is_dir():
        files = sorted(x for x in p.iterdir() if x.name.endswith(".mcap"))
        if not files:
            active = sorted(x.name for x in p.iterdir() if x.name.endswith(ACTIVE_SUFFIX))
            hint = (f"; {len(active)} unfinished .active file(s) there: run `kinefuse log "
                    f"recover` on them first" if active else "")
            raise LogFormatError(f"no .mcap files in {p}{hint}")
        return files
    if not p.exists():
        raise LogFormatError(f"log not found: {p}")
    if p.name.endswith(ACTIVE_SUFFIX):
        raise LogFormatError(f"{p} is an unfinished segment; run `kinefuse log recover {p}` first")
    return [p]


def iter_messages(files: Iterable[Path], topics: Iterable[str] | None = None,
                  topic_prefix: str | None = None) -> Iterator[LogMessage]:
    """Messages of ``topics`` (or all, or those starting with ``topic_prefix``), segment after
    segment, each segment in log-time order. Raises LogFormatError for an unreadable file."""
    wanted = set(topics) if topics is not None else None
    for f in files:
        try:
            with open(f, "rb") as fh:
                reader = make_reader(fh)
                summary = reader.get_summary()
                sel: list[str] | None = None
                if summary is not None and (wanted is not None or topic_prefix is not None):
                    sel = [c.topic for c in summary.channels.values()
                           if (wanted is not None and c.topic in wanted)
                           or (topic_prefix is not None and c.topic.startswith(topic_prefix))]
                    if not sel:
                        continue
                for schema, channel, msg in reader.iter_messages(topics=sel, log_time_order=True):
                    if wanted is not None or topic_prefix is not None:
                        if not ((wanted is not None and channel.topic in wanted) or
                                (topic_prefix is not None
                                 and channel.topic.startswith(topic_prefix))):
                            continue
                    yield LogMessage(channel.topic, schema.name if schema else "",
                                     msg.log_time, msg.publish_time, msg.sequence, msg.data)
        except (McapError, OSError, ValueError, EOFError) as exc:
            raise LogFormatError(f"{f}: cannot read MCAP: {exc}") from exc


def session_metadata(file: Path) -> dict[str, dict[str, str]]:
    """All metadata records of one file, by name. Raises LogFormatError."""
    try:
        with open(file, "rb") as fh:
            return {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    except (McapError, OSError, ValueError) as exc:
        raise LogFormatError(f"{file}: cannot read metadata: {exc}") from exc


def read_sync_exchanges(path: str | Path) -> dict[str, list[SyncExchange]]:
    """The raw clock-sync exchanges of a log (``/clock/sync``), by node, in log order: feed one
    node's list to :func:`edge.clock.refit` to redo its fits offline. Raises LogFormatError."""
    from edge.recorder import schemas as S

    out: dict[str, list[SyncExchange]] = {}
    for m in iter_messages(log_files(path), topics=["/clock/sync"]):
        try:
            x = S.SyncExchangeMsg.FromString(m.data)
        except Exception as exc:  # protobuf's DecodeError: a damaged record
            raise LogFormatError(f"/clock/sync record does not decode: {exc}") from exc
        out.setdefault(x.source, []).append(SyncExchange(
            int(x.boot), int(x.host_t1_ns), int(x.node_t2_us), int(x.node_t3_us),
            int(x.host_t4_ns)))
    return out
