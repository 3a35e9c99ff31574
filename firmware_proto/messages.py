"""The message table: the single source of truth of the node <-> host wire protocol.

Everything else is derived from :data:`MESSAGES`: the Python codec's struct layouts, the generated C
header (``c/kf_messages.h`` / ``.c``, see :mod:`firmware_proto.gen_c`), the tables in
``PROTOCOL.md`` and the protocol version :data:`PROTOCOL_VERSION`, which is a hash of the table's
canonical text (:func:`canonical_text`). Changing a name, a type, an order or an id changes the
version, so a node built from another table is detected at HELLO and the user is told to reflash.

All multi-byte fields are little-endian. Field kinds: ``u8 u16 u32 u64 i16 f32`` and ``strN`` (N
bytes of ASCII, NUL padded). A message may end with a repeated record (SAMPLE carries 1..16
samples): the payload then holds the fixed fields, a u8 count, and ``count`` records.
"""

from __future__ import annotations

import enum
import hashlib
import struct
from dataclasses import dataclass

#: struct format character and size in bytes for each field kind.
KINDS: dict[str, tuple[str, int]] = {
    "u8": ("B", 1),
    "u16": ("H", 2),
    "u32": ("I", 4),
    "u64": ("Q", 8),
    "i16": ("h", 2),
    "f32": ("f", 4),
}


@dataclass(frozen=True, slots=True)
class Field:
    """One payload field: ``name``, ``kind`` (see :data:`KINDS`, or ``strN``), unit and meaning."""

    name: str
    kind: str
    doc: str = ""

    @property
    def fmt(self) -> str:
        if self.kind.startswith("str"):
            return f"{int(self.kind[3:])}s"
        return KINDS[self.kind][0]

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.fmt)


@dataclass(frozen=True, slots=True)
class Record:
    """A repeated record at the end of a payload, preceded by a u8 count."""

    name: str
    fields: tuple[Field, ...]
    max_count: int

    @property
    def fmt(self) -> str:
        return "<" + "".join(f.fmt for f in self.fields)

    @property
    def size(self) -> int:
        return struct.calcsize(self.fmt)


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """One message: id, name, direction (``node->host`` or ``host->node``), fields, record."""

    type_id: int
    name: str
    direction: str
    fields: tuple[Field, ...]
    doc: str
    record: Record | None = None

    @property
    def fmt(self) -> str:
        return "<" + "".join(f.fmt for f in self.fields) + ("B" if self.record else "")

    @property
    def fixed_size(self) -> int:
        """Bytes before the first record (including the record count when there is a record)."""
        return struct.calcsize(self.fmt)

    @property
    def max_payload(self) -> int:
        return self.fixed_size + (self.record.size * self.record.max_count if self.record else 0)


F = Field
_SAMPLE_RECORD = Record(
    "samples",
    (
        F("t_us", "u32", "node clock at the measurement, us (wraps every 71.6 min)"),
        F("ax", "i16", "accelerometer x, raw counts"),
        F("ay", "i16", "accelerometer y, raw counts"),
        F("az", "i16", "accelerometer z, raw counts"),
        F("gx", "i16", "gyroscope x, raw counts"),
        F("gy", "i16", "gyroscope y, raw counts"),
        F("gz", "i16", "gyroscope z, raw counts"),
        F("mx", "i16", "magnetometer x, raw counts (already in the accel/gyro axes)"),
        F("my", "i16", "magnetometer y, raw counts"),
        F("mz", "i16", "magnetometer z, raw counts"),
        F("temp", "i16", "die temperature, raw counts"),
        F("flags", "u8", "SampleFlags bits: 1 acc clipped, 2 gyro clipped, 4 mag overflow, "
                          "8 FIFO overflow, 16 mag stale (no new mag reading)"),
    ),
    max_count=16,
)

#: The message table. Ids: 0x0_ session, 0x1_ data, 0x2_ time, 0x3_ configuration, 0x4_ health.
MESSAGES: tuple[MessageSpec, ...] = (
    MessageSpec(0x01, "HELLO", "host->node", (
        F("host_version", "u16", "the host's protocol version (informational)"),
    ), "Ask the node to introduce itself; it answers INFO."),
    MessageSpec(0x02, "INFO", "node->host", (
        F("serial", "u32", "node serial number"),
        F("fw_major", "u8"), F("fw_minor", "u8"), F("fw_patch", "u8"),
        F("boot_count", "u16", "incremented at every boot; a new value means the node rebooted"),
        F("chip", "str16", "IMU chip model, e.g. 'ICM-20948'"),
        F("acc_fs_g", "f32", "accelerometer full scale, g"),
        F("gyro_fs_dps", "f32", "gyroscope full scale, deg/s"),
        F("acc_scale", "f32", "accelerometer LSB -> m/s^2"),
        F("gyro_scale", "f32", "gyroscope LSB -> rad/s"),
        F("mag_scale", "f32", "magnetometer LSB -> uT"),
        F("temp_scale", "f32", "temperature LSB -> degC (temp_c = raw * scale + offset)"),
        F("temp_offset", "f32", "degC"),
        F("odr_hz", "f32", "output data rate, Hz"),
        F("samples_per_frame", "u8", "samples packed into one SAMPLE frame"),
        F("streaming", "u8", "1 while streaming"),
    ), "Node identity, chip and scales. Sent in reply to HELLO, at every boot (unsolicited) and "
       "after every accepted CONFIG (the scales may have changed)."),
    MessageSpec(0x10, "SAMPLE", "node->host", (), "Raw samples, oldest first.",
                record=_SAMPLE_RECORD),
    MessageSpec(0x20, "SYNC_REQ", "host->node", (
        F("host_t1_ns", "u64", "host monotonic clock when the request was sent, ns (echoed)"),
    ), "Time-sync request; the node answers SYNC_RESP at once."),
    MessageSpec(0x21, "SYNC_RESP", "node->host", (
        F("host_t1_ns", "u64", "echo of the request's host_t1_ns"),
        F("node_t2_us", "u32", "node clock when the request was received, us"),
        F("node_t3_us", "u32", "node clock when this response was sent, us"),
    ), "Time-sync response (NTP-style four timestamps with the host's receive time)."),
    MessageSpec(0x30, "CONFIG", "host->node", (
        F("odr_hz", "u16", "output data rate, Hz; 0 keeps the current one; a rate the node "
                           "cannot run is refused (NACK)"),
        F("acc_fs_g", "u8", "accelerometer full scale, g (2, 4, 8, 16 on the ICM-20948); 0 keeps"),
        F("gyro_fs_dps", "u16", "gyroscope full scale, deg/s (250, 500, 1000, 2000); 0 keeps"),
        F("samples_per_frame", "u8", "1..16"),
        F("streaming", "u8", "1 start streaming, 0 stop"),
    ), "Configure and start/stop. Answered by ACK then INFO, or by NACK."),
    MessageSpec(0x31, "ACK", "node->host", (
        F("ack_seq", "u16", "sequence number of the accepted command"),
        F("ack_type", "u8", "message type of the accepted command"),
    ), "Command accepted."),
    MessageSpec(0x32, "NACK", "node->host", (
        F("ack_seq", "u16", "sequence number of the refused command"),
        F("ack_type", "u8", "message type of the refused command"),
        F("reason", "u8", "1 unknown message, 2 bad value, 3 busy"),
        F("detail", "str24", "which value was refused"),
    ), "Command refused."),
    MessageSpec(0x40, "STATUS", "node->host", (
        F("uptime_ms", "u32", "ms since boot"),
        F("dropped_samples", "u32", "samples lost on the node (FIFO overflow, TX queue full)"),
        F("crc_errors", "u32", "host frames the node rejected"),
        F("rx_frames", "u32", "host frames the node accepted"),
        F("battery_mv", "u16", "battery voltage, mV (0 when powered over the cable)"),
        F("battery_pct", "u8", "state of charge, % (255 unknown)"),
    ), "Health counters, sent at 1 Hz while connected."),
    MessageSpec(0x4F, "ERROR", "node->host", (
        F("code", "u16", "1 IMU not found, 2 IMU read failed, 3 mag not found, 4 internal"),
        F("text", "str32", "human-readable detail"),
    ), "Something went wrong on the node."),
)

BY_ID: dict[int, MessageSpec] = {m.type_id: m for m in MESSAGES}
BY_NAME: dict[str, MessageSpec] = {m.name: m for m in MESSAGES}


class MsgType(enum.IntEnum):
    """Message type ids, generated from :data:`MESSAGES`."""

    HELLO = 0x01
    INFO = 0x02
    SAMPLE = 0x10
    SYNC_REQ = 0x20
    SYNC_RESP = 0x21
    CONFIG = 0x30
    ACK = 0x31
    NACK = 0x32
    STATUS = 0x40
    ERROR = 0x4F


#: Frame header: protocol version (u16), message type (u8), node id (u8), sequence (u16).
HEADER_FMT = "<HBBH"
HEADER_SIZE = struct.calcsize(HEADER_FMT)
CRC_SIZE = 2
#: Largest payload of any message, bytes.
MAX_PAYLOAD = max(m.max_payload for m in MESSAGES)
#: Largest unencoded frame (header + payload + CRC), bytes.
MAX_FRAME = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE
#: Largest COBS-encoded frame without delimiters (one overhead byte per started 254-byte run).
MAX_ENCODED = MAX_FRAME + MAX_FRAME // 254 + 1


def canonical_text() -> str:
    """The table as canonical text; hashing it gives the protocol version.

    Includes the framing constants too, so a header or CRC change also changes the version.
    """
    lines = [f"header {HEADER_FMT} crc16-ccitt-false cobs delimiter 00"]
    for m in MESSAGES:
        lines.append(f"msg {m.type_id:#04x} {m.name} {m.direction}")
        lines.extend(f"  field {f.name} {f.kind}" for f in m.fields)
        if m.record is not None:
            lines.append(f"  record {m.record.name} max {m.record.max_count}")
            lines.extend(f"    field {f.name} {f.kind}" for f in m.record.fields)
    return "\n".join(lines) + "\n"


def _version() -> int:
    # 16 bits of SHA-256: two different tables share a version with probability 1/65536.
    return int.from_bytes(hashlib.sha256(canonical_text().encode()).digest()[:2], "little")


PROTOCOL_VERSION: int = _version()


def _check_table() -> None:
    ids = [m.type_id for m in MESSAGES]
    if len(set(ids)) != len(ids) or len(BY_NAME) != len(MESSAGES):
        raise RuntimeError("duplicate message id or name in firmware_proto.messages")
    if {t.name: int(t) for t in MsgType} != {m.name: m.type_id for m in MESSAGES}:
        raise RuntimeError("MsgType does not match MESSAGES")


_check_table()
