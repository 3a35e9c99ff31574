"""Hypothesis fuzzing of the decoder: garbage never raises anything but ProtocolError (and nothing
at all unless asked), and a valid frame after garbage is never lost."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_proto.codec import Decoder, Message, encode, make
from firmware_proto.errors import ProtocolError
from firmware_proto.messages import MAX_ENCODED

GOOD = [
    make("SAMPLE", node=7, seq=321, items=[(99, 1, 0, -1, 0, 0, 0, 5, 5, 5, 0, 0)] * 3),
    make("SYNC_RESP", node=7, seq=322, host_t1_ns=10**15, node_t2_us=5, node_t3_us=9),
    make("ACK", node=7, seq=323, ack_seq=4, ack_type=0x30),
]

garbage = st.one_of(
    st.binary(max_size=3 * MAX_ENCODED),
    st.lists(st.sampled_from([b"\x00", b"\x01", b"\xff", b"\x02\x03", b"\x00\x00"]),
             max_size=200).map(b"".join),
    # pieces of valid frames: truncated and spliced
    st.tuples(st.sampled_from(GOOD), st.integers(0, 60), st.integers(0, 60)).map(
        lambda t: encode(t[0])[t[1]:t[1] + t[2]]),
)


def _chunks(data: bytes, sizes: list[int]) -> list[bytes]:
    out, i = [], 0
    for s in sizes:
        out.append(data[i:i + s])
        i += s
    out.append(data[i:])
    return out


@settings(max_examples=400, deadline=None)
@given(garbage, st.lists(st.integers(0, 200), max_size=20))
def test_garbage_never_raises_when_not_asked(junk: bytes, sizes: list[int]) -> None:
    d = Decoder()
    for c in _chunks(junk, sizes):
        d.feed(c)
    assert len(d._buf) <= MAX_ENCODED


@settings(max_examples=400, deadline=None)
@given(garbage, st.lists(st.integers(0, 200), max_size=20))
def test_garbage_raises_only_protocol_errors(junk: bytes, sizes: list[int]) -> None:
    d = Decoder(raise_errors=True)
    for c in _chunks(junk, sizes):
        try:
            d.feed(c)
        except ProtocolError:
            pass
        while True:  # drain what the raise left behind
            try:
                d.feed(b"")
                break
            except ProtocolError:
                pass


@settings(max_examples=400, deadline=None)
@given(garbage, st.sampled_from(GOOD), st.lists(st.integers(0, 200), max_size=20),
       st.booleans())
def test_valid_frame_after_garbage_is_never_lost(junk: bytes, msg: Message, sizes: list[int],
                                                 raising: bool) -> None:
    d = Decoder(raise_errors=raising)
    got: list[Message] = []
    for c in _chunks(junk + encode(msg) + encode(GOOD[2]), sizes):
        pending = True
        while pending:
            try:
                got += d.feed(c)
                pending = False
            except ProtocolError:
                c = b""
    assert got[-2:] == [msg, GOOD[2]]
