"""A real full disk: a size-limited tmpfs (needs root to mount; skipped otherwise, the injected
ENOSPC and free-space tests in tests/unit/test_recorder.py cover the same logic without root)."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from edge.recorder import Recorder, RecorderConfig
from edge.recorder.check import check_log
from edge.recorder.synthetic import cctv_frames, frame, imu_sample, jpeg


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a size-limited tmpfs needs root and mount(8)")
    d = tmp_path / "disk"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], capture_output=True)


def _feed(rec: Recorder, n: int, jp: bytes, img: object) -> int:
    t0 = time.monotonic_ns()
    for i in range(n):
        t = t0 + i * 40_000_000
        for k in range(9):
            rec.write_imu(imu_sample("torso", i * 9 + k, t + k * 4_444_444))
        rec.write_frame(frame("ceiling", i, t, img), jpeg_bytes=jp)  # type: ignore[arg-type]
        time.sleep(0.003)
    return n * 9


def test_retention_keeps_a_real_small_disk_from_filling(small_disk: Path) -> None:
    img = cctv_frames(1)[0]
    jp = jpeg(img)  # ~57 kB: 4 MB hold ~70 frames
    rec = Recorder(RecorderConfig(directory=small_disk, free_space_floor_bytes=1_500_000,
                                  segment_max_bytes=700_000, chunk_size_bytes=128_000,
                                  retention_interval_s=0.02))
    rec.start()
    _feed(rec, 250, jp, img)  # ~14 MB through a 4 MB disk
    st = rec.stop()
    codes = [d.code for d in rec.poll_diagnostics()]
    assert "retention_deleted" in codes
    assert st.dropped_total == 0, st.dropped  # deleting old segments kept up: nothing dropped
    files = sorted(small_disk.glob("*.mcap"))
    assert files and not list(small_disk.glob("*.active"))
    for f in files:
        assert check_log(f).ok
    assert shutil.disk_usage(small_disk).free > 0


def test_enospc_on_a_real_full_disk(small_disk: Path) -> None:
    img = cctv_frames(1)[0]
    jp = jpeg(img)
    rec = Recorder(RecorderConfig(directory=small_disk, free_space_floor_bytes=0,
                                  chunk_size_bytes=128_000, resume_after_s=1000.0))
    rec.start()
    sent = _feed(rec, 150, jp, img)  # ~8.5 MB into 4 MB: the disk fills
    st = rec.stop()  # no crash, returns
    codes = [d.code for d in rec.poll_diagnostics()]
    assert "disk_level_no_video" in codes
    assert "reserve_released" in codes  # the reserve let the full segment get its summary
    assert not list(small_disk.glob("*.active"))
    seqs: list[int] = []
    for f in sorted(small_disk.glob("*.mcap")):
        assert check_log(f).ok, check_log(f).problems
        with open(f, "rb") as fh:
            seqs += [d.seq for _s, _c, _m, d in make_reader(
                fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=["/imu/torso"])]
    assert seqs[:100] == list(range(100))  # everything before the disk filled is intact
    # every IMU sample is in the log or counted as dropped (written + dropped == sent)
    assert st.written["/imu/torso"] + sum(st.dropped.get("/imu/torso", {}).values()) == sent
