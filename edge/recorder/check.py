"""A doctor for logs: structure, chunk CRCs, summary, channels and schemas (``log info --check``).

Independent of the recorder's own classes where it matters: schemas are decoded from the
FileDescriptorSet stored in the file (through ``mcap_protobuf``'s decoder), so a log whose
schemas do not describe its messages is caught.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from google.protobuf import descriptor_pb2
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from edge import topics as T
from edge.recorder.errors import SalvageError
from edge.recorder.salvage import MAGIC, scan


@dataclass
class CheckReport:
    """Findings of :func:`check_log`: ``problems`` empty means the file is healthy."""

    path: Path
    passed: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _summary_crc_ok(buf: bytes) -> tuple[bool, str]:
    # Footer: opcode, length(20), summary_start u64, summary_offset_start u64, crc u32
    foot = len(buf) - len(MAGIC) - 29
    if foot < len(MAGIC):
        return False, "file too short for a footer"
    op, ln, s_start, _s_off, crc = struct.unpack_from("<BQQQI", buf, foot)
    if op != 0x02 or ln != 20:
        return False, "no footer record before the closing magic"
    if s_start == 0:
        return False, "footer says there is no summary section"
    if crc == 0:
        return True, "summary CRC not written (0)"
    calc = zlib.crc32(buf[s_start:foot + 1 + 8 + 16])
    if calc != crc:
        return False, f"summary CRC mismatch (stored {crc:#010x}, computed {calc:#010x})"
    return True, f"summary CRC {crc:#010x} ok"


def check_log(path: str | Path, decode_samples: bool = True) -> CheckReport:
    """Check one finished MCAP file. Never raises for a bad file: problems are reported."""
    p = Path(path)
    rep = CheckReport(p)
    try:
        buf = p.read_bytes()
    except OSError as exc:
        rep.problems.append(f"cannot read: {exc}")
        return rep
    if not buf.startswith(MAGIC):
        rep.problems.append("missing MCAP magic at the start: not an MCAP file")
        return rep
    if not buf.endswith(MAGIC):
        rep.problems.append("missing closing magic: unfinished or truncated file "
                            "(try `kinefuse log recover`)")
    else:
        ok, msg = _summary_crc_ok(buf)
        (rep.passed if ok else rep.problems).append(msg)
    try:
        sc = scan(p)
    except SalvageError as exc:
        rep.problems.append(str(exc))
        return rep
    if sc.finished:
        op, ln = struct.unpack_from("<BQ", buf, sc.valid_end)
        stored = struct.unpack_from("<I", buf, sc.valid_end + 9)[0] if op == 0x0F else 0
        if stored:
            calc = zlib.crc32(buf[: sc.valid_end])
            if calc != stored:
                rep.problems.append(f"data section CRC mismatch (stored {stored:#010x}, "
                                    f"computed {calc:#010x})")
            else:
                rep.passed.append(f"data section CRC {stored:#010x} ok")
        else:
            rep.warnings.append("no data section CRC (salvaged file, or another writer)")
    if sc.chunk_crc_errors:
        rep.problems.append(f"{sc.chunk_crc_errors} chunk(s) fail their CRC")
    if not sc.finished:
        rep.problems.append(f"data section is not cleanly terminated: {sc.stop_reason}")
    else:
        rep.passed.append(f"{len(sc.chunks)} chunks decompress and match their CRCs")
    try:
        with open(p, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            if summary is None:
                rep.problems.append("no summary section")
                return rep
            st = summary.statistics
            if st is None:
                rep.problems.append("summary has no statistics record")
            else:
                if st.message_count != sc.message_count:
                    rep.problems.append(f"statistics say {st.message_count} messages, the "
                                        f"chunks hold {sc.message_count}")
                else:
                    rep.passed.append(f"statistics match the data: {st.message_count} messages")
                if st.chunk_count != len(sc.chunks):
                    rep.problems.append(f"statistics say {st.chunk_count} chunks, found "
                                        f"{len(sc.chunks)}")
            if len(summary.chunk_indexes) != len(sc.chunks):
                rep.problems.append(f"{len(summary.chunk_indexes)} chunk indexes for "
                                    f"{len(sc.chunks)} chunks")
            _check_channels(rep, summary)
            if decode_samples:
                _decode_one_per_channel(rep, reader, summary)
            names = {m.name for m in reader.iter_metadata()}
            if "kinefuse.session" not in names:
                rep.problems.append("no kinefuse.session metadata (UTC anchor missing)")
            else:
                rep.passed.append(f"metadata records: {', '.join(sorted(names))}")
    except (McapError, OSError, ValueError, KeyError, EOFError) as exc:
        rep.problems.append(f"the mcap reader failed: {type(exc).__name__}: {exc}")
    return rep


def _check_channels(rep: CheckReport, summary: object) -> None:
    schemas = summary.schemas  # type: ignore[attr-defined]
    channels = summary.channels  # type: ignore[attr-defined]
    bad = 0
    for ch in channels.values():
        if ch.message_encoding != "protobuf":
            rep.problems.append(f"{ch.topic}: message encoding {ch.message_encoding!r}")
            bad += 1
            continue
        sc = schemas.get(ch.schema_id)
        if sc is None:
            rep.problems.append(f"{ch.topic}: schema id {ch.schema_id} is not in the file")
            bad += 1
            continue
        if sc.encoding != "protobuf":
            rep.problems.append(f"{ch.topic}: schema encoding {sc.encoding!r}")
            bad += 1
        fds = descriptor_pb2.FileDescriptorSet()
        try:
            fds.ParseFromString(sc.data)
        except Exception as exc:  # protobuf raises DecodeError
            rep.problems.append(f"{ch.topic}: schema {sc.name} data is not a "
                                f"FileDescriptorSet ({exc})")
            bad += 1
            continue
        names = {f"{f.package}.{m.name}" for f in fds.file for m in f.message_type}
        if sc.name not in names:
            rep.problems.append(f"{ch.topic}: schema {sc.name} is not defined by its own "
                                "descriptor set")
            bad += 1
        try:
            spec = T.lookup(ch.topic)
        except KeyError:
            rep.warnings.append(f"{ch.topic}: not in the topic table")
            continue
        if spec.schema != sc.name:
            rep.problems.append(f"{ch.topic}: schema {sc.name}, the topic table says "
                                f"{spec.schema}")
            bad += 1
    if not bad:
        rep.passed.append(f"{len(channels)} channels, {len(schemas)} schemas consistent with "
                          "the topic table")


def _decode_one_per_channel(rep: CheckReport, reader: object, summary: object) -> None:
    channels = summary.channels  # type: ignore[attr-defined]
    counts = summary.statistics.channel_message_counts if summary.statistics else {}  # type: ignore[attr-defined]
    todo = {c.topic for c in channels.values() if counts.get(c.id, 0) > 0}
    done: set[str] = set()
    try:
        for _s, ch, _m, _dec in reader.iter_decoded_messages(log_time_order=False):  # type: ignore[attr-defined]
            done.add(ch.topic)
            if done >= todo:
                break
    except Exception as exc:  # any decoding failure is a finding, not a crash
        rep.problems.append(f"decoding with the stored schemas failed: {type(exc).__name__}: "
                            f"{exc}")
        return
    missing = todo - done
    if missing:
        rep.problems.append(f"no decodable message on {sorted(missing)}")
    else:
        rep.passed.append(f"a message of each of {len(done)} non-empty channels decodes with "
                          "the stored schema")
