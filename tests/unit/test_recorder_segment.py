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
