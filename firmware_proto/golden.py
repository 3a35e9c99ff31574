"""Golden vectors: complete wire frames (``vectors/NAME.bin``) and their decoded form
(``vectors/NAME.json``), checked against both the Python and the C codec by the test suite.

``python -m firmware_proto.golden`` rewrites them; do that only when the message table (and so the
protocol version) changed, and review the diff: a vector that changes while the version does not
is a codec bug.
"""

from __future__ import annotations

import json
import math
import struct
import sys
from pathlib import Path
from typing import Any

from firmware_proto.codec import Message, encode, make, message_to_json
from firmware_proto.messages import BY_NAME, PROTOCOL_VERSION

VECTOR_DIR = Path(__file__).resolve().parent / "vectors"


def f32(x: float) -> float:
    """The float64 value of the nearest binary32 (what a round trip through the wire gives)."""
    out: float = struct.unpack("<f", struct.pack("<f", x))[0]
    return out


def _sample(t_us: int, acc: tuple[int, int, int], gyro: tuple[int, int, int],
            mag: tuple[int, int, int], temp: int, flags: int) -> tuple[int, ...]:
    return (t_us, *acc, *gyro, *mag, temp, flags)


def build() -> dict[str, Message]:
    """The vector set, by name."""
    g = 9.80665
    v: dict[str, Message] = {
        "hello": make("HELLO", node=0, seq=0, host_version=PROTOCOL_VERSION),
        "info_icm20948": make(
            "INFO", node=3, seq=1, serial=0x00C0FFEE, fw_major=1, fw_minor=4, fw_patch=2,
            boot_count=17, chip="ICM-20948", acc_fs_g=f32(8.0), gyro_fs_dps=f32(1000.0),
            acc_scale=f32(g / 4096.0), gyro_scale=f32(math.radians(1.0) / 32.8),
            mag_scale=f32(0.15), temp_scale=f32(1.0 / 333.87), temp_offset=f32(21.0),
            odr_hz=f32(225.0), samples_per_frame=3, streaming=0),
        "sample_rest_1": make("SAMPLE", node=1, seq=42, items=[
            _sample(1_000_000, (12, -7, 4096), (0, 1, -1), (210, -35, -402), 1500, 0)]),
        "sample_extremes_3": make("SAMPLE", node=4, seq=65535, items=[
            _sample(0xFFFFFFF0, (32767, -32768, 0), (-32768, 32767, 0), (0, 0, 0), -1, 0x01 | 0x02),
            _sample(0xFFFFFFFF, (-1, -1, -1), (256, -256, 255), (4912, -4912, 0), 0, 0x04 | 0x10),
            _sample(0x00000004, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0, 0x08)]),
        # 16 samples of non-zero bytes only: a frame longer than one 254-byte COBS block.
        "sample_full_16": make("SAMPLE", node=2, seq=0x0101, items=[
            _sample(0x01010101 + i * 0x01010101 % 0x7F7F7F7F | 0x01010101,
                    (0x0101 + i, 0x0202 + i, 0x0303 + i), (-0x0101 - i, 0x1111, 0x2222),
                    (0x3333, -0x3333, 0x0505), 0x0707, 0x11) for i in range(16)]),
        "sync_req": make("SYNC_REQ", node=5, seq=900, host_t1_ns=123_456_789_012_345),
        "sync_resp": make("SYNC_RESP", node=5, seq=77, host_t1_ns=0xFEDCBA9876543210,
                          node_t2_us=4_000_000_000, node_t3_us=4_000_000_012),
        "config": make("CONFIG", node=3, seq=2, odr_hz=225, acc_fs_g=8, gyro_fs_dps=1000,
                       samples_per_frame=3, streaming=1),
        "ack": make("ACK", node=3, seq=3, ack_seq=2, ack_type=0x30),
        "nack": make("NACK", node=3, seq=4, ack_seq=9, ack_type=0x30, reason=2,
                     detail="gyro_fs_dps"),
        "status": make("STATUS", node=1, seq=1000, uptime_ms=3_600_000, dropped_samples=3,
                       crc_errors=1, rx_frames=7200, battery_mv=3870, battery_pct=81),
        "error": make("ERROR", node=255, seq=12, code=3, text="AK09916 not found on aux bus"),
    }
    return v


def write(directory: Path = VECTOR_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for name, msg in build().items():
        (directory / f"{name}.bin").write_bytes(encode(msg))
        doc = message_to_json(msg)
        doc["version"] = PROTOCOL_VERSION
        (directory / f"{name}.json").write_text(json.dumps(doc, indent=2) + "\n")
        out.append(directory / f"{name}.bin")
    return out


def load(directory: Path = VECTOR_DIR) -> list[tuple[str, bytes, dict[str, Any]]]:
    """(name, frame bytes, expected JSON) for every vector on disk, sorted by name."""
    return [(p.stem, p.read_bytes(), json.loads(p.with_suffix(".json").read_text()))
            for p in sorted(directory.glob("*.bin"))]


def to_harness_text(doc: dict[str, Any]) -> str:
    """The line format the C test harness reads and writes (``c/test_harness.c``)::

        type SAMPLE / node 1 / seq 42 / field NAME VALUE ... / item I NAME VALUE ...
    """
    spec = BY_NAME[doc["type"]]
    lines = [f"type {doc['type']}", f"node {doc['node']}", f"seq {doc['seq']}"]
    for f in spec.fields:
        val = doc["fields"][f.name]
        if f.kind.startswith("str"):
            lines.append(f"field {f.name} {val}")
        elif f.kind == "f32":
            lines.append(f"field {f.name} {val!r}")
        else:
            lines.append(f"field {f.name} {int(val)}")
    if spec.record is not None:
        for i, rec in enumerate(doc["items"]):
            for f in spec.record.fields:
                lines.append(f"item {i} {f.name} {int(rec[f.name])}")
    return "\n".join(lines) + "\n"


def main() -> int:
    for p in write():
        print(f"wrote {p} and {p.with_suffix('.json').name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
