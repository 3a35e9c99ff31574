"""The protocol layer's exception tree: every error the codec raises is a :class:`ProtocolError`.

Each class has a ``kind``, the key under which :class:`firmware_proto.codec.Decoder` counts it.
"""

from __future__ import annotations


class ProtocolError(Exception):
    """Base of every wire-protocol error."""

    kind = "protocol"


class FramingError(ProtocolError):
    """The bytes between two delimiters are not valid COBS."""

    kind = "cobs"


class ShortFrame(ProtocolError):
    """A frame shorter than header + CRC."""

    kind = "short"


class FrameTooLong(ProtocolError):
    """More bytes without a delimiter than the longest legal frame (the length ceiling)."""

    kind = "too_long"


class CrcError(ProtocolError):
    """The CRC-16/CCITT-FALSE does not match (corruption on the link)."""

    kind = "crc"


class VersionMismatch(ProtocolError):
    """A well-formed frame from a node built from another message table.

    ``got`` is the node's protocol version, ``expected`` the host's, ``node`` the node id.
    """

    kind = "version"

    def __init__(self, got: int, expected: int, node: int = -1, msg_type: int = -1) -> None:
        self.got = got
        self.expected = expected
        self.node = node
        self.msg_type = msg_type
        super().__init__(
            f"node {node} speaks protocol version {got:#06x} but this host speaks {expected:#06x}: "
            "reflash the node with the firmware built from this kinefuse release "
            "(firmware_proto/c)"
        )


class UnknownMessage(ProtocolError):
    """A message type id that is not in the table."""

    kind = "unknown_type"


class PayloadError(ProtocolError):
    """The payload does not fit its message's layout (length, record count, text)."""

    kind = "payload"


class EncodeError(ProtocolError):
    """A message that cannot be encoded (missing field, value out of range, too many records)."""

    kind = "encode"


#: Every kind the decoder counts, in a stable order.
DECODE_ERROR_KINDS: tuple[str, ...] = (
    FramingError.kind, ShortFrame.kind, FrameTooLong.kind, CrcError.kind, VersionMismatch.kind,
    UnknownMessage.kind, PayloadError.kind,
)
