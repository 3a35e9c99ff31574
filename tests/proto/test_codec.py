"""Codec round trips, COBS/CRC against independent references, decoder behaviour."""

from __future__ import annotations

import binascii
import hashlib
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto import messages as tbl
from firmware_proto.codec import (
    Decoder,
    Message,
    cobs_decode,
    cobs_encode,
    decode_frame,
    encode,
    make,
)
from firmware_proto.errors import (
    CrcError,
    EncodeError,
    FrameTooLong,
    FramingError,
    PayloadError,
    ProtocolError,
    UnknownMessage,
    VersionMismatch,
)
from firmware_proto.golden import f32
from firmware_proto.messages import MAX_ENCODED, MESSAGES, PROTOCOL_VERSION, MsgType

_RANGES = {"u8": (0, 0xFF), "u16": (0, 0xFFFF), "u32": (0, 2**32 - 1), "u64": (0, 2**64 - 1),
           "i16": (-(2**15), 2**15 - 1)}


def _value(kind: str) -> st.SearchStrategy:
    if kind == "f32":
        return st.floats(width=32, allow_nan=False)
    if kind.startswith("str"):
        alphabet = st.characters(min_codepoint=1, max_codepoint=127)
        return st.text(alphabet, max_size=int(kind[3:]))
    lo, hi = _RANGES[kind]
    return st.integers(lo, hi)


@st.composite
def messages(draw: st.DrawFn, spec: tbl.MessageSpec | None = None) -> Message:
    spec = spec or draw(st.sampled_from(MESSAGES))
    fields = {f.name: draw(_value(f.kind)) for f in spec.fields}
    items: list[tuple[int, ...]] = []
    if spec.record is not None:
        n = draw(st.integers(1, spec.record.max_count))
        items = [tuple(draw(_value(f.kind)) for f in spec.record.fields) for _ in range(n)]
    return make(spec.name, node=draw(st.integers(0, 255)), seq=draw(st.integers(0, 0xFFFF)),
                items=items, **fields)


def _f32_fields(msg: Message) -> Message:
    fields = {k: (f32(v) if isinstance(v, float) else v) for k, v in msg.fields.items()}
    return Message(msg.type, msg.node, msg.seq, fields, msg.items)


@settings(max_examples=300, deadline=None)
@given(messages())
def test_round_trip_every_message(msg: Message) -> None:
    wire = encode(msg)
    assert wire[0] == 0 and wire[-1] == 0 and 0 not in wire[1:-1]
    assert len(wire) - 2 <= MAX_ENCODED
    assert decode_frame(wire[1:-1]) == _f32_fields(msg)
    assert Decoder(raise_errors=True).feed(wire) == [_f32_fields(msg)]


def _reference_cobs() -> Any:
    """An independent COBS (Rust corncobs or C cobs, whichever the test extra installed)."""
    try:
        import corncobs

        return corncobs
    except ImportError:
        return pytest.importorskip("cobs.cobs", reason="needs corncobs or cobs (test extra)")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=1200))
def test_cobs_matches_reference_implementation(data: bytes) -> None:
    ref = _reference_cobs()
    enc = cobs_encode(data)
    assert enc == ref.encode(data)
    assert cobs_decode(enc) == data == ref.decode(enc)


@pytest.mark.parametrize("n", [0, 1, 253, 254, 255, 508, 509])
def test_cobs_block_boundaries(n: int) -> None:
    ref = _reference_cobs()
    for data in (b"\x01" * n, b"\x01" * n + b"\x00", b"\x00" + b"\x07" * n):
        assert cobs_encode(data) == ref.encode(data)
        assert cobs_decode(cobs_encode(data)) == data


def test_crc_is_ccitt_false() -> None:
    # CRC-16/CCITT-FALSE check value (Greg Cook's CRC catalogue): 0x29B1 over "123456789".
    assert binascii.crc_hqx(b"123456789", 0xFFFF) == 0x29B1


def test_version_is_hash_of_the_table() -> None:
    text = tbl.canonical_text()
    assert PROTOCOL_VERSION == int.from_bytes(hashlib.sha256(text.encode()).digest()[:2], "little")
    for m in MESSAGES:
        assert f"msg {m.type_id:#04x} {m.name}" in text
        for f in m.fields:
            assert f"field {f.name} {f.kind}" in text


def test_changing_the_table_changes_the_version(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = tbl.BY_NAME["CONFIG"]
    changed = tbl.MessageSpec(spec.type_id, spec.name, spec.direction,
                              spec.fields[:-1] + (tbl.Field("streaming", "u16"),), spec.doc)
    monkeypatch.setattr(tbl, "MESSAGES", tuple(changed if m is spec else m for m in tbl.MESSAGES))
    assert tbl._version() != PROTOCOL_VERSION


def _sample_msg(seq: int = 1, node: int = 2) -> Message:
    return make("SAMPLE", node=node, seq=seq,
                items=[(seq * 1000, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 0)])


def test_decoder_any_chunking() -> None:
    msgs = [_sample_msg(i) for i in range(50)]
    wire = b"".join(encode(m) for m in msgs)
    for step in (1, 2, 3, 7, 64, len(wire)):
        d = Decoder()
        got = []
        for i in range(0, len(wire), step):
            got += d.feed(wire[i:i + step])
        assert got == msgs
        assert d.frames == 50 and d.stats().total_errors == 0


def test_decoder_counts_errors_by_kind_and_resyncs() -> None:
    good = [_sample_msg(i) for i in range(4)]
    w = [encode(m) for m in good]
    bad_crc = bytearray(w[1])
    bad_crc[5] ^= 0x40
    wrong_ver = encode(good[2], version=PROTOCOL_VERSION ^ 0x5555)
    stream = w[0] + bytes(bad_crc) + b"\x00\x02\x00" + wrong_ver + w[3]
    d = Decoder()
    assert d.feed(stream) == [good[0], good[3]]
    assert d.errors["crc"] == 1
    assert d.errors["cobs"] == 1  # 0x02 claims one data byte that is not there
    assert d.errors["version"] == 1
    assert d.last_version_mismatch is not None
    assert d.last_version_mismatch.got == PROTOCOL_VERSION ^ 0x5555
    assert "reflash" in str(d.last_version_mismatch)


def test_decoder_length_ceiling() -> None:
    d = Decoder()
    junk = bytes([0x55]) * (MAX_ENCODED * 3)
    for i in range(0, len(junk), 100):
        assert d.feed(junk[i:i + 100]) == []
    assert len(d._buf) <= MAX_ENCODED  # memory stays bounded
    m = _sample_msg(9)
    assert d.feed(encode(m)) == [m]
    assert d.errors["too_long"] == 1
    # an over-long run inside one chunk, delimited on both sides
    assert Decoder().feed(b"\x00" + junk + encode(m)) == [m]


def test_raise_mode_raises_protocol_errors_and_loses_nothing() -> None:
    msgs = [_sample_msg(i) for i in range(3)]
    bad = bytearray(encode(msgs[1]))
    bad[3] ^= 1
    stream = encode(msgs[0]) + bytes(bad) + encode(msgs[2])
    d = Decoder(raise_errors=True)
    with pytest.raises(CrcError):
        d.feed(stream)
    assert d.feed(b"") == [msgs[0], msgs[2]]
    assert d.frames == 2 and d.errors["crc"] == 1


@pytest.mark.parametrize(("raw", "exc"), [
    (struct.pack("<HBBH", PROTOCOL_VERSION, 0x7E, 1, 1), UnknownMessage),
    (struct.pack("<HBBH", PROTOCOL_VERSION, MsgType.ACK, 1, 1) + b"\x01", PayloadError),
    (struct.pack("<HBBHB", PROTOCOL_VERSION, MsgType.SAMPLE, 1, 1, 0), PayloadError),
    (struct.pack("<HBBHB", PROTOCOL_VERSION, MsgType.SAMPLE, 1, 1, 2) + bytes(25), PayloadError),
    (struct.pack("<HBBH", PROTOCOL_VERSION + 1 & 0xFFFF, MsgType.HELLO, 1, 1) + b"\0\0",
     VersionMismatch),
])
def test_decode_rejects_bad_payloads(raw: bytes, exc: type[ProtocolError]) -> None:
    body = raw + struct.pack("<H", binascii.crc_hqx(raw, 0xFFFF))
    with pytest.raises(exc):
        decode_frame(cobs_encode(body))


def test_decode_rejects_bad_cobs() -> None:
    with pytest.raises(FramingError):
        decode_frame(b"\x05\x01")
    with pytest.raises(FramingError):
        decode_frame(b"\x02\x00\x01")


def test_encode_errors_are_clear() -> None:
    with pytest.raises(EncodeError, match="missing field 'streaming'"):
        encode(make("CONFIG", odr_hz=1, acc_fs_g=2, gyro_fs_dps=250, samples_per_frame=1))
    with pytest.raises(EncodeError, match="unknown message"):
        make("NOPE")
    with pytest.raises(EncodeError, match="records"):
        encode(make("SAMPLE", items=[]))
    with pytest.raises(EncodeError, match="ACK"):
        encode(make("ACK", ack_seq=70000, ack_type=1))
    with pytest.raises(EncodeError, match="ASCII"):
        encode(make("ERROR", code=1, text="température"))
    with pytest.raises(FrameTooLong):
        Decoder(raise_errors=True).feed(b"\x00" + b"\x09" * (MAX_ENCODED + 1) + b"\x00")
