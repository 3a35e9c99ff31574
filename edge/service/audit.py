"""Audit a recorded session: is every segment a valid MCAP file, how many messages per topic,
which dropout records. The fault test and ``kinefuse bench service`` use it to prove that every
sample that reached the host is either in the log or accounted for by a dropout record.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from edge.recorder.salvage import ACTIVE_SUFFIX


@dataclass
class SessionAudit:
    files: list[Path] = field(default_factory=list)
    invalid: dict[str, str] = field(default_factory=dict)  # file -> why
    active_left: list[Path] = field(default_factory=list)  # unfinished (.active) segments
    counts: dict[str, int] = field(default_factory=dict)  # topic -> messages
    dropouts: dict[str, dict[str, int]] = field(default_factory=dict)  # topic -> reason -> n
    imu_seqs: dict[str, list[int]] = field(default_factory=dict)  # node -> seqs (if asked)
    events: list[tuple[str, str, str]] = field(default_factory=list)  # (source, kind, message)

    @property
    def valid(self) -> bool:
        return bool(self.files) and not self.invalid and not self.active_left

    def dropped(self, topic: str) -> int:
        return sum(self.dropouts.get(topic, {}).values())


def audit_dir(directory: str | os.PathLike[str], *, imu_seqs: bool = False) -> SessionAudit:
    """Read every finished segment in ``directory`` in full (summary, then every message through
    its CRC-checked chunks); a file the reader rejects is listed in ``invalid``."""
    d = Path(directory)
    out = SessionAudit()
    out.active_left = sorted(d.glob(f"*.mcap{ACTIVE_SUFFIX}"))
    files = sorted(d.glob("*.mcap"))
    out.files = files
    for p in files:
        try:
            _read_file(p, out, imu_seqs)
        except Exception as exc:  # noqa: BLE001 - any reader failure means "not valid"
            out.invalid[str(p)] = f"{type(exc).__name__}: {exc}"
    return out


def audit_file(path: Path, into: SessionAudit, imu_seqs: bool = False) -> None:
    """Add one finished segment's counts to ``into`` (raises on an unreadable file)."""
    into.files.append(path)
    _read_file(path, into, imu_seqs)


def _read_file(path: Path, out: SessionAudit, want_seqs: bool) -> None:
    from mcap.reader import make_reader

    from edge.recorder import schemas as S

    dropout_cls = S.message_class("kinefuse.Dropout")
    event_cls = S.message_class("kinefuse.DriverEvent")
    imu_cls = S.message_class("kinefuse.ImuSample")
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError("no summary section (unfinished file)")
        for _schema, channel, message in reader.iter_messages():
            topic = channel.topic
            out.counts[topic] = out.counts.get(topic, 0) + 1
            if topic == "/dropouts":
                m = dropout_cls()
                m.ParseFromString(message.data)
                per = out.dropouts.setdefault(m.topic, {})
                per[m.reason] = per.get(m.reason, 0) + int(m.count)
            elif topic == "/events":
                m = event_cls()
                m.ParseFromString(message.data)
                out.events.append((m.source, m.kind, m.message))
            elif want_seqs and topic.startswith("/imu/"):
                m = imu_cls()
                m.ParseFromString(message.data)
                out.imu_seqs.setdefault(m.node, []).append(int(m.seq))

