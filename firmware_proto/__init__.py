"""The node <-> host wire protocol (PROTOCOL.md).

Public API: :data:`PROTOCOL_VERSION`, :class:`MsgType`, :class:`Message`, :func:`make`,
:func:`encode`, :class:`Decoder` (and :class:`DecoderStats`), the table :data:`MESSAGES`, and the
exceptions in :mod:`firmware_proto.errors` (all subclasses of :class:`ProtocolError`).
"""

from firmware_proto.codec import (
    Decoder,
    DecoderStats,
    Message,
    decode_frame,
    encode,
    make,
    message_from_json,
    message_to_json,
)
from firmware_proto.errors import ProtocolError, VersionMismatch
from firmware_proto.messages import MAX_ENCODED, MESSAGES, PROTOCOL_VERSION, MsgType

__all__ = [
    "MAX_ENCODED", "MESSAGES", "PROTOCOL_VERSION", "Decoder", "DecoderStats", "Message",
    "MsgType", "ProtocolError", "VersionMismatch", "decode_frame", "encode", "make",
    "message_from_json", "message_to_json",
]
