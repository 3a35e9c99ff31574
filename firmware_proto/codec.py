"""Sans-I/O codec of the wire protocol: :func:`encode` a :class:`Message` to bytes, and a
:class:`Decoder` fed arbitrary chunks of bytes that returns the messages it completes.

Wire format of one frame (PROTOCOL.md)::

    0x00  COBS( header | payload | crc16 )  0x00
    header = version u16, type u8, node u8, seq u16   (little-endian)
    crc16  = CRC-16/CCITT-FALSE over header | payload  (binascii.crc_hqx(data, 0xFFFF)), LE

The leading delimiter makes any single corrupted or lost byte cost at most one frame (a lost
trailing delimiter would otherwise merge two frames); the decoder skips empty frames.

The decoder never raises unless built with ``raise_errors=True``; it counts every error by kind
(:attr:`Decoder.errors`) and resynchronises on the next delimiter. In raise mode it raises only
:class:`~firmware_proto.errors.ProtocolError` subclasses; the state stays consistent, and messages
decoded before the bad frame are returned by the next :meth:`Decoder.feed` call (feed ``b""``).
"""

from __future__ import annotations

import binascii
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, NamedTuple

from firmware_proto.errors import (
    DECODE_ERROR_KINDS,
    CrcError,
    EncodeError,
    FrameTooLong,
    FramingError,
    PayloadError,
    ProtocolError,
    ShortFrame,
    UnknownMessage,
    VersionMismatch,
)
from firmware_proto.messages import (
    BY_ID,
    BY_NAME,
    HEADER_FMT,
    HEADER_SIZE,
    MAX_ENCODED,
    PROTOCOL_VERSION,
    MessageSpec,
    MsgType,
)

FieldValue = int | float | str

_HEADER = struct.Struct(HEADER_FMT)
_CRC = struct.Struct("<H")


_NO_FIELDS: Mapping[str, FieldValue] = MappingProxyType({})


class Message(NamedTuple):
    """One decoded (or to-be-encoded) message (immutable).

    ``fields`` maps field names to values (ints, floats, str for ``strN`` fields); ``items`` holds
    the repeated records (SAMPLE's samples) as tuples in the table's field order, e.g.
    ``(t_us, ax, ay, az, gx, gy, gz, mx, my, mz, temp, flags)``. (A NamedTuple rather than a
    frozen dataclass: building one is several times cheaper, which the decoder's speed needs.)
    """

    type: MsgType
    node: int = 0
    seq: int = 0
    fields: Mapping[str, FieldValue] = _NO_FIELDS
    items: tuple[tuple[int, ...], ...] = ()

    @property
    def spec(self) -> MessageSpec:
        return BY_ID[int(self.type)]

    def records(self) -> list[dict[str, int]]:
        """The repeated records as dicts keyed by field name."""
        rec = self.spec.record
        if rec is None:
            return []
        names = [f.name for f in rec.fields]
        return [dict(zip(names, it, strict=True)) for it in self.items]


def make(kind: str | MsgType, node: int = 0, seq: int = 0,
         items: Iterable[Iterable[int]] = (), **fields: FieldValue) -> Message:
    """Build a :class:`Message` by name: ``make("CONFIG", node=1, seq=3, odr_hz=225, ...)``.

    Raises :class:`EncodeError` for an unknown message name.
    """
    if isinstance(kind, str):
        spec = BY_NAME.get(kind)
        if spec is None:
            raise EncodeError(f"unknown message {kind!r}; known: {', '.join(BY_NAME)}")
        kind = MsgType(spec.type_id)
    return Message(kind, node, seq, dict(fields), tuple(tuple(i) for i in items))


# --- COBS ----------------------------------------------------------------------------------------
def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data`` (no delimiter added). The output contains no 0x00 byte.

    A trailing run of exactly 254 non-zero bytes ends with the 0xFF block and no extra 0x01,
    as in the reference implementation (Cheshire & Baker 1999) and the C codec.
    """
    out = bytearray()
    blocks = data.split(b"\x00")
    last = len(blocks) - 1
    for i, block in enumerate(blocks):
        while len(block) >= 254:
            out.append(0xFF)
            out += block[:254]
            block = block[254:]
            if not block and i == last:
                return bytes(out)
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(enc: bytes) -> bytes:
    """Decode one COBS frame (delimiters already removed). Raises :class:`FramingError`."""
    if b"\x00" in enc:
        raise FramingError("0x00 inside a COBS frame")
    n = len(enc)
    if n < 255:
        # Fast path: no 0xFF block fits, so every code byte after the first stands exactly where
        # the decoded data has a zero: overwrite the code bytes in place and drop the first.
        out = bytearray(enc)
        i = enc[0] if n else 0
        while i < n:
            c = out[i]
            out[i] = 0
            i += c
        if i > n:
            raise FramingError(f"COBS block runs {i - n} bytes past the frame end")
        return bytes(out[1:])
    out = bytearray()
    i = 0
    while i < n:
        code = enc[i]
        j = i + code
        if j > n:
            raise FramingError(f"COBS block at offset {i} runs {j - n} bytes past the frame end")
        out += enc[i + 1:j]
        if code != 0xFF and j < n:
            out.append(0)
        i = j
    return bytes(out)


# --- payloads ------------------------------------------------------------------------------------
class _Layout:
    """Precompiled struct layout of one message spec."""

    __slots__ = ("spec", "fixed", "names", "str_fields", "record", "rec_size", "max_count")

    def __init__(self, spec: MessageSpec) -> None:
        self.spec = spec
        self.fixed = struct.Struct(spec.fmt)
        self.names = tuple(f.name for f in spec.fields)
        self.str_fields = frozenset(f.name for f in spec.fields if f.kind.startswith("str"))
        self.record = struct.Struct(spec.record.fmt) if spec.record else None
        self.rec_size = spec.record.size if spec.record else 0
        self.max_count = spec.record.max_count if spec.record else 0


_LAYOUTS: dict[int, _Layout] = {tid: _Layout(s) for tid, s in BY_ID.items()}
_TYPES: dict[int, MsgType] = {int(t): t for t in MsgType}
#: tuple.__new__ skips the NamedTuple's Python-level __new__ (a third of a microsecond a frame)
_new_message = tuple.__new__


def encode_payload(msg: Message) -> bytes:
    """The payload bytes of ``msg``. Raises :class:`EncodeError`."""
    lay = _LAYOUTS.get(int(msg.type))
    if lay is None:
        raise EncodeError(f"unknown message type {int(msg.type):#04x}")
    values: list[Any] = []
    for name in lay.names:
        if name not in msg.fields:
            raise EncodeError(f"{lay.spec.name}: missing field {name!r}")
        v: Any = msg.fields[name]
        if name in lay.str_fields:
            try:
                v = str(v).encode("ascii")
            except UnicodeEncodeError as exc:
                raise EncodeError(f"{lay.spec.name}.{name}: text must be ASCII: {v!r}") from exc
        values.append(v)
    extra = set(msg.fields) - set(lay.names)
    if extra:
        raise EncodeError(f"{lay.spec.name}: unknown field(s) {sorted(extra)}")
    if lay.record is None:
        if msg.items:
            raise EncodeError(f"{lay.spec.name} has no repeated records")
    else:
        if not 1 <= len(msg.items) <= lay.max_count:
            raise EncodeError(
                f"{lay.spec.name}: {len(msg.items)} records, allowed 1..{lay.max_count}")
        values.append(len(msg.items))
    try:
        out = lay.fixed.pack(*values)
        if lay.record is not None:
            out += b"".join(lay.record.pack(*it) for it in msg.items)
    except struct.error as exc:
        raise EncodeError(f"{lay.spec.name}: {exc}") from exc
    return out


def encode(msg: Message, *, version: int = PROTOCOL_VERSION) -> bytes:
    """The complete frame of ``msg`` on the wire, delimiters included. Raises :class:`EncodeError`.

    ``version`` is only for tests and simulators that must pretend to be an old node.
    """
    if not (0 <= msg.node <= 0xFF and 0 <= msg.seq <= 0xFFFF):
        raise EncodeError(f"node id {msg.node} must be 0..255 and seq {msg.seq} 0..65535")
    body = _HEADER.pack(version, int(msg.type), msg.node, msg.seq) + encode_payload(msg)
    body += _CRC.pack(binascii.crc_hqx(body, 0xFFFF))
    return b"\x00" + cobs_encode(body) + b"\x00"


def decode_frame(enc: bytes, *, version: int = PROTOCOL_VERSION) -> Message:
    """Decode one frame's COBS bytes (without delimiters). Raises ProtocolError subclasses."""
    n = len(enc)
    if 0 < n < 255 and b"\x00" not in enc:
        # cobs_decode's fast path, inlined: this function runs once per frame
        buf = bytearray(enc)
        i = enc[0]
        while i < n:
            c = buf[i]
            buf[i] = 0
            i += c
        if i > n:
            raise FramingError(f"COBS block runs {i - n} bytes past the frame end")
        del buf[0]
        raw: bytes | bytearray = buf
    else:
        raw = cobs_decode(enc)
    if len(raw) < HEADER_SIZE + 2:
        raise ShortFrame(f"frame of {len(raw)} bytes is shorter than header + CRC")
    crc = binascii.crc_hqx(raw[:-2], 0xFFFF)
    got = raw[-2] | (raw[-1] << 8)
    if crc != got:
        raise CrcError(f"CRC {got:#06x} != computed {crc:#06x} over {len(raw) - 2} bytes")
    ver, tid, node, seq = _HEADER.unpack_from(raw)
    if ver != version:
        raise VersionMismatch(ver, version, node, tid)
    lay = _LAYOUTS.get(tid)
    if lay is None:
        raise UnknownMessage(f"unknown message type {tid:#04x} from node {node}")
    plen = len(raw) - HEADER_SIZE - 2
    fixed = lay.fixed.size
    if lay.record is None:
        if plen != fixed:
            raise PayloadError(f"{lay.spec.name} payload is {plen} bytes, expected {fixed}")
        vals = lay.fixed.unpack_from(raw, HEADER_SIZE)
        items: tuple[tuple[int, ...], ...] = ()
    else:
        if plen < fixed:
            raise PayloadError(f"{lay.spec.name} payload is {plen} bytes, at least {fixed} needed")
        vals = lay.fixed.unpack_from(raw, HEADER_SIZE)
        count = vals[-1]
        vals = vals[:-1]
        if not 1 <= count <= lay.max_count or plen != fixed + count * lay.rec_size:
            raise PayloadError(f"{lay.spec.name} with {count} records has {plen} payload bytes")
        start = HEADER_SIZE + fixed
        if count == 1:
            items = (lay.record.unpack_from(raw, start),)
        else:
            items = tuple(lay.record.iter_unpack(raw[start:start + count * lay.rec_size]))
    if not lay.names:
        return _new_message(Message, (_TYPES[tid], node, seq, _NO_FIELDS, items))
    fields: dict[str, FieldValue] = dict(zip(lay.names, vals, strict=True))
    for name in lay.str_fields:
        b = fields[name]
        assert isinstance(b, bytes)
        try:
            fields[name] = b.rstrip(b"\x00").decode("ascii")
        except UnicodeDecodeError as exc:
            raise PayloadError(f"{lay.spec.name}.{name} is not ASCII text") from exc
    return _new_message(Message, (_TYPES[tid], node, seq, fields, items))


@dataclass(frozen=True, slots=True)
class DecoderStats:
    """Counters of one :class:`Decoder`: bytes fed, frames decoded, errors by kind."""

    bytes_in: int
    frames: int
    errors: dict[str, int]

    @property
    def total_errors(self) -> int:
        return sum(self.errors.values())


class Decoder:
    """Byte-stream decoder. ``feed(chunk) -> list[Message]``; resyncs on the next delimiter.

    ``max_encoded`` is the length ceiling: a run of more bytes without a delimiter is dropped
    (counted once as ``too_long``) up to the next delimiter, so garbage cannot grow memory.
    ``last_error`` keeps the latest error; ``last_version_mismatch`` the latest
    :class:`VersionMismatch` (the driver uses it to tell the user to reflash).
    """

    def __init__(self, *, raise_errors: bool = False, max_encoded: int = MAX_ENCODED,
                 version: int = PROTOCOL_VERSION) -> None:
        self.raise_errors = raise_errors
        self.max_encoded = max_encoded
        self.version = version
        self.errors: dict[str, int] = {k: 0 for k in DECODE_ERROR_KINDS}
        self.frames = 0
        self.bytes_in = 0
        self.last_error: ProtocolError | None = None
        self.last_version_mismatch: VersionMismatch | None = None
        self._buf = b""
        self._discarding = False
        self._backlog: list[bytes] = []
        self._pending: list[Message] = []

    def stats(self) -> DecoderStats:
        return DecoderStats(self.bytes_in, self.frames, dict(self.errors))

    def reset(self) -> None:
        """Forget any partial frame (e.g. after reopening the port); counters are kept."""
        self._buf = b""
        self._discarding = False
        self._backlog.clear()

    def _error(self, exc: ProtocolError) -> None:
        self.errors[exc.kind] = self.errors.get(exc.kind, 0) + 1
        self.last_error = exc
        if isinstance(exc, VersionMismatch):
            self.last_version_mismatch = exc

    def feed(self, data: bytes) -> list[Message]:
        """Add bytes; return the messages completed so far, in order."""
        out = self._pending
        self._pending = []
        if data:
            self.bytes_in += len(data)
            parts = (self._buf + data).split(b"\x00") if self._buf else data.split(b"\x00")
            rest = parts.pop()
            if self._discarding and parts:
                parts[0] = b""  # the tail of an over-long run: dropped, already counted
                self._discarding = False
            if len(rest) > self.max_encoded:
                if not self._discarding:
                    self._error(FrameTooLong(f"{len(rest)} bytes without a delimiter"))
                self._discarding = True
                rest = b""
            self._buf = rest
            if self._backlog:
                self._backlog.extend(parts)
                parts = self._backlog
                self._backlog = []
        else:
            parts = self._backlog
            self._backlog = []
        decode = decode_frame
        ver = self.version
        limit = self.max_encoded
        n0 = len(out)
        for k, part in enumerate(parts):
            if not part:
                continue
            try:
                if len(part) > limit:
                    raise FrameTooLong(f"frame of {len(part)} encoded bytes > ceiling {limit}")
                out.append(decode(part, version=ver))
            except ProtocolError as exc:
                self._error(exc)
                if self.raise_errors:
                    self.frames += len(out) - n0
                    self._pending = out
                    self._backlog = parts[k + 1:]
                    raise
        self.frames += len(out) - n0
        return out


def message_to_json(msg: Message) -> dict[str, Any]:
    """A JSON-ready dict (the golden vectors' format)."""
    d: dict[str, Any] = {
        "type": msg.type.name, "node": msg.node, "seq": msg.seq, "fields": dict(msg.fields),
    }
    if msg.spec.record is not None:
        d["items"] = msg.records()
    return d


def message_from_json(d: Mapping[str, Any]) -> Message:
    """Inverse of :func:`message_to_json`. Raises :class:`EncodeError` on a bad document."""
    try:
        spec = BY_NAME[d["type"]]
        items: tuple[tuple[int, ...], ...] = ()
        if spec.record is not None:
            names = [f.name for f in spec.record.fields]
            items = tuple(tuple(int(r[n]) for n in names) for r in d["items"])
        return Message(MsgType(spec.type_id), int(d["node"]), int(d["seq"]),
                       dict(d["fields"]), items)
    except (KeyError, TypeError, ValueError) as exc:
        raise EncodeError(f"bad message document: {exc!r}") from exc
