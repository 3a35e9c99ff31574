"""SegmentWriter's fast message path writes exactly what the mcap Writer's add_message does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from edge.recorder import segment as S
from edge.recorder.segment import FileSystem, SegmentWriter


def _write(path: Path, fast: bool, monkeypatch: pytest.MonkeyPatch) -> bytes:
    if not fast:
        monkeypatch.setattr(S._FastMessages, "attach", classmethod(lambda cls, w: None))
    seg = SegmentWriter(path, FileSystem(), chunk_size=4096, compression="lz4", t_open_ns=0)
    assert (seg._fast is not None) == fast
    rng = np.random.default_rng(5)
    topics = ["/imu/torso", "/imu/left_forearm", "/camera/image", "/events"]
    for i in range(600):
        topic = topics[int(rng.integers(0, len(topics)))]
        # out-of-order log times too (the statistics keep the min and max)
        t = 1_700_000_000_000_000_000 + int(rng.integers(-10**6, 10**9))
        data = rng.integers(0, 256, int(rng.integers(0, 3000)), dtype=np.uint8).tobytes()
        seg.add(seg.channel(topic), t, t + 5, data, i * 7919 + (1 << 33))  # sequence wraps
        if i == 300:
            seg.flush(fsync=False)  # a chunk closed early, as the recorder's 1 s flush does
    final = seg.finish()
    monkeypatch.undo()
    return final.read_bytes()


def test_fast_message_path_writes_the_same_bytes(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    fast = _write(tmp_path / "fast.mcap.active", True, monkeypatch)
    slow = _write(tmp_path / "slow.mcap.active", False, monkeypatch)
    assert fast == slow
    with open(tmp_path / "fast.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 600
        assert sum(1 for _ in reader.iter_messages()) == 600


def test_a_reused_imu_message_serialises_as_a_fresh_one() -> None:
    """encode.fill_imu_message on one message per node gives the bytes of a fresh imu_message
    for every sample, whatever the previous one held (zeros after non-zeros, NaN, -0.0,
    negative counts, sequence and clock wrap values)."""
    from edge.recorder import encode as E
    from edge.types import ImuSample

    rng = np.random.default_rng(8)
    specials = [0.0, -0.0, float("nan"), 1e-300, -9.81]
    reused = None
    for i in range(400):
        def vec() -> np.ndarray:
            if rng.random() < 0.3:
                return np.array([specials[int(rng.integers(0, len(specials)))]
                                 for _ in range(3)])
            return rng.normal(0, 10, 3)

        def raw() -> tuple[int, int, int]:
            if rng.random() < 0.3:
                return (0, 0, 0)
            return tuple(int(x) for x in rng.integers(-32768, 32768, 3))  # type: ignore[return-value]

        s = ImuSample("torso" if i % 3 else "left_forearm", int(rng.integers(0, 2**40)) * (i % 2),
                      int(rng.integers(0, 2**33)), int(rng.integers(-2**62, 2**62)),
                      int(rng.integers(0, 2**62)) * (i % 5 != 0), raw(), raw(), raw(), vec(),
                      vec(), vec(), specials[i % len(specials)], int(rng.integers(0, 4)))
        off = int(rng.integers(-2**40, 2**60))
        fresh = E.imu_message(s, off).SerializeToString()
        reused = E.fill_imu_message(reused, s, off) if reused is not None else \
            E.imu_message(s, off)
        assert reused.SerializeToString() == fresh
