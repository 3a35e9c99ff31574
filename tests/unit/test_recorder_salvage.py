"""Salvage of interrupted files (truncated anywhere) and the doctor check on damaged ones."""

from __future__ import annotations

import random
import shutil
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from edge.recorder import Recorder, RecorderConfig, SalvageError, salvage, scan
from edge.recorder.check import check_log
from edge.recorder.synthetic import cctv_frames, frame, imu_sample, jpeg


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rec")
    rec = Recorder(RecorderConfig(directory=d, free_space_floor_bytes=0, chunk_size_bytes=8_000))
    rec.start()
    img = cctv_frames(1, w=96, h=64)[0]
    jp = jpeg(img)
    t0 = time.monotonic_ns()
    for i in range(1500):
        rec.write_imu(imu_sample("torso", i, t0 + i * 4_444_444))
        if i % 9 == 0:
            rec.write_frame(frame("ceiling", i // 9, t0 + i * 4_444_444, img), jpeg_bytes=jp)
    rec.stop()
    return next(d.glob("*.mcap"))


def _seqs(path: Path) -> list[int]:
    with open(path, "rb") as fh:
        r = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [d.seq for _s, _c, _m, d in r.iter_decoded_messages(topics=["/imu/torso"])]


def test_truncated_anywhere_salvages_to_a_valid_prefix(finished: Path, tmp_path: Path) -> None:
    data = finished.read_bytes()
    full = scan(finished)
    assert full.finished and len(full.chunks) > 10
    chunk_ends = [c.end for c in full.chunks]
    rng = random.Random(5)
    cuts = sorted({rng.randrange(200, full.valid_end) for _ in range(25)}
                  | {e for e in chunk_ends[:4]} | {e - 1 for e in chunk_ends[:4]}
                  | {e + 1 for e in chunk_ends[:4]})
    for cut in cuts:
        p = tmp_path / "x.mcap.active"
        p.write_bytes(data[:cut])
        res = salvage(p)
        assert res.path == tmp_path / "x.mcap" and not p.exists()
        rep = check_log(res.path)
        assert rep.ok, (cut, rep.problems)
        seqs = _seqs(res.path)
        # every complete chunk is kept: the messages are exactly those of the chunks that end
        # before the cut, and they form a gap-free prefix
        complete = [c for c in full.chunks if c.end <= cut]
        expect = sum(full.channel_counts_for(c, "/imu/torso") for c in complete)
        assert seqs == list(range(expect)), cut
        res.path.unlink()


def test_salvage_of_a_finished_file_changes_nothing(finished: Path, tmp_path: Path) -> None:
    p = tmp_path / "f.mcap"
    shutil.copy(finished, p)
    before = p.read_bytes()
    res = salvage(p)
    assert res.already_finished and p.read_bytes() == before


def test_not_mcap_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "junk.mcap.active"
    p.write_bytes(b"hello world" * 10)
    with pytest.raises(SalvageError, match="not an MCAP file"):
        salvage(p)
    p.write_bytes(b"")
    with pytest.raises(SalvageError):
        salvage(p)


def test_check_finds_a_flipped_byte_in_a_chunk(finished: Path, tmp_path: Path) -> None:
    assert check_log(finished).ok
    rep = scan(finished)
    c = rep.chunks[3]
    data = bytearray(finished.read_bytes())
    data[c.end - 100] ^= 0xFF  # inside the compressed payload
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    r = check_log(bad)
    assert not r.ok
    assert any("CRC" in p or "data section" in p for p in r.problems), r.problems


def test_check_finds_a_truncated_file(finished: Path, tmp_path: Path) -> None:
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(finished.read_bytes()[:-50])
    r = check_log(bad)
    assert not r.ok and any("closing magic" in p for p in r.problems)


def test_check_finds_a_damaged_summary(finished: Path, tmp_path: Path) -> None:
    data = bytearray(finished.read_bytes())
    data[-60] ^= 0x01  # inside the summary offsets / footer region
    bad = tmp_path / "sum.mcap"
    bad.write_bytes(bytes(data))
    r = check_log(bad)
    assert not r.ok


def test_check_finds_a_flipped_byte_outside_chunks(finished: Path, tmp_path: Path) -> None:
    """Metadata records are not in chunks: the data-section CRC catches damage there."""
    rep = scan(finished)
    md = rep.metadata_indexes[0]
    data = bytearray(finished.read_bytes())
    data[md.offset + md.length - 3] ^= 0x20  # a letter of a metadata value
    bad = tmp_path / "md.mcap"
    bad.write_bytes(bytes(data))
    r = check_log(bad)
    assert not r.ok and any("data section CRC mismatch" in p for p in r.problems), r.problems
