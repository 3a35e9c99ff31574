"""The recorder end to end on a temp directory: what goes in comes out, rotation, retention,
overflow accounting, the full-disk degradation order, salvage at start-up, dead readers."""

from __future__ import annotations

import errno
import threading
import time
from collections import Counter
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from edge.recorder import Recorder, RecorderConfig, RecorderError, SessionMetadata
from edge.recorder.check import check_log
from edge.recorder.pump import pump
from edge.recorder.segment import FileSystem
from edge.recorder.synthetic import cctv_frames, frame, imu_sample, jpeg
from edge.types import SEGMENTS, DriverEvent, EventKind, SubjectMeasurements

CAL = {"K": [500.0, 0, 360, 0, 500, 288, 0, 0, 1], "width": 720, "height": 576,
       "D": [0.0] * 5, "frame_id": "camera"}
TF = {"camera": ("world", (1.0, 2.0, 3.0), (0.0, 1.0, 0.0, 0.0))}


def _meta() -> SessionMetadata:
    return SessionMetadata(device_name="bench-board", rig={"nodes": list(SEGMENTS), "fps": 25},
                           subject=SubjectMeasurements(0.38, 0.30, 0.27, 0.52),
                           calibration={"camera_rms_px": 0.4}, firmware={"torso": "1.2.0"},
                           config_text="[recorder]\nname = 'x'\n", camera_calibration=CAL,
                           static_transforms=TF)


def _cfg(tmp: Path, **kw: Any) -> RecorderConfig:
    kw.setdefault("free_space_floor_bytes", 0)
    return RecorderConfig(directory=tmp, **kw)


def _read_dir(d: Path) -> dict[str, list[tuple[Any, Any, Any]]]:
    """topic -> [(channel, message, decoded)] over all finished segments, generic decoder."""
    out: dict[str, list[tuple[Any, Any, Any]]] = {}
    for f in sorted(d.glob("*.mcap")):
        with open(f, "rb") as fh:
            for _s, ch, msg, dec in make_reader(
                    fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                out.setdefault(ch.topic, []).append((ch, msg, dec))
    return out


def test_round_trip_times_metadata_and_attachment(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path), _meta())
    rec.start()
    t0 = time.monotonic_ns()
    img = cctv_frames(1, w=160, h=120)[0]
    for i in range(300):
        for node in SEGMENTS:
            assert rec.write_imu(imu_sample(node, i, t0 + i * 4_444_444))
        if i % 9 == 0:
            rec.write_frame(frame("ceiling", i // 9, t0 + i * 4_444_444, img))
            rec.write_pose(t0 + i * 4_444_444, {"torso": (1, 0, 0, 0)},
                           {"root": (0, 0, 1), "neck": (0, 0, 1.5)},
                           joints2d={"left_hand": (10.0, 20.0)}, confidence={"left_hand": 0.9})
    rec.write_event(DriverEvent("torso", EventKind.REBOOT, t0, "rebooted", {"n": 1}))
    rec.write_clock_fit("torso", t0, 12345, 3.5, 800.0, 200)
    rec.write_dropout("/imu/torso", 3, t0, t0 + 10, reason="device", source="torso")
    rec.write_log("info", "hello", t_ns=t0)
    st = rec.stop()
    assert st.dropped_total == 0
    files = list(tmp_path.glob("*.mcap"))
    assert len(files) == 1 and not list(tmp_path.glob("*.active"))
    rep = check_log(files[0])
    assert rep.ok, rep.problems
    assert any("data section CRC" in p for p in rep.passed)
    with open(files[0], "rb") as fh:  # the mcap package's own CRC validation agrees
        n_valid = sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages())
    with open(files[0], "rb") as fh:
        from mcap.stream_reader import StreamReader

        n_stream = sum(1 for r in StreamReader(fh, validate_crcs=True).records
                       if type(r).__name__ == "Message")
    assert n_valid == n_stream == sum(rec.status().written.values())
    got = _read_dir(tmp_path)
    for node in SEGMENTS:
        msgs = got[f"/imu/{node}"]
        assert [d.seq for _, _, d in msgs] == list(range(300))
        for ch, m, d in msgs[:5]:
            assert m.log_time == d.t_recv_ns + rec.utc_offset_ns  # log_time = receive time
            assert m.publish_time == d.t_sample_ns + rec.utc_offset_ns  # publish = sample time
            assert d.timestamp.ToNanoseconds() == m.publish_time
            assert ch.metadata["expected_rate_hz"] == "225"
    assert len(got["/camera/image"]) == len(got["/camera/frame_info"]) == 34
    assert got["/camera/image"][0][2].format == "jpeg"
    assert len(got["/tf"]) == len(got["/skeleton"]) == len(got["/vision/joints2d"]) == 34
    assert got["/vision/joints2d"][0][2].joints[0].confidence == pytest.approx(0.9)
    assert got["/events"][0][2].kind == "reboot"
    assert got["/clock/fit"][0][2].drift_ppm == 3.5
    assert got["/dropouts"][0][2].count == 3
    assert got["/log"][0][2].message == "hello"
    assert got["/camera/calibration"][0][2].K[0] == 500.0
    assert got["/tf_static"][0][2].transforms[0].translation.z == 3.0
    with open(files[0], "rb") as fh:
        r = make_reader(fh)
        meta = {m.name: m.metadata for m in r.iter_metadata()}
        atts = list(r.iter_attachments())
    s = meta["kinefuse.session"]
    assert int(s["utc_offset_ns"]) == rec.utc_offset_ns
    assert int(s["utc_anchor_ns"]) - int(s["mono_anchor_ns"]) == rec.utc_offset_ns
    assert s["device_name"] == "bench-board"
    assert meta["kinefuse.subject"]["upper_arm_m"] == "0.3"
    assert meta["kinefuse.versions"]["firmware.torso"] == "1.2.0"
    assert "fps" in meta["kinefuse.rig"] and "camera_rms_px" in meta["kinefuse.calibration"]
    assert [a.name for a in atts] == ["kinefuse.toml"] and atts[0].data.startswith(b"[recorder]")


def test_rotation_by_size_gives_self_contained_segments(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path, segment_max_bytes=100_000, chunk_size_bytes=16_000), _meta())
    rec.start()
    t0 = time.monotonic_ns()
    img = cctv_frames(1, w=320, h=240)[0]
    jp = jpeg(img)
    n_frames = 60
    for i in range(n_frames):
        rec.write_frame(frame("ceiling", i, t0 + i * 40_000_000, img), jpeg_bytes=jp)
        for k in range(9):
            rec.write_imu(imu_sample("torso", i * 9 + k, t0 + i * 40_000_000 + k * 4_444_444))
        if i == n_frames // 2:
            rec.set_camera_calibration({**CAL, "K": [640.0, 0, 360, 0, 640, 288, 0, 0, 1]})
        time.sleep(0.002)
    rec.stop()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) >= 3, files
    total: Counter[str] = Counter()
    offsets, indexes, last_fx = set(), [], []
    for f in files:
        with open(f, "rb") as fh:
            r = make_reader(fh, decoder_factories=[DecoderFactory()])
            sess = next(m.metadata for m in r.iter_metadata() if m.name == "kinefuse.session")
            offsets.add(sess["utc_offset_ns"])
            indexes.append(int(sess["segment_index"]))
            cals = [d for _s, _c, _m, d in r.iter_decoded_messages(topics=["/camera/calibration"])]
            last_fx.append(cals[-1].K[0])
    assert len(offsets) == 1  # one UTC anchor for the whole session, in every segment
    assert indexes == list(range(len(files)))
    assert last_fx[0] == 500.0 and last_fx[-1] == 640.0  # the updated latch is repeated
    for f in files:
        assert check_log(f).ok, (f, check_log(f).problems)
        with open(f, "rb") as fh:
            r = make_reader(fh)
            summ = r.get_summary()
            assert summ is not None
            topics = {c.topic for c in summ.channels.values()}
            assert {"/imu/torso", "/camera/image", "/tf_static", "/camera/calibration"} <= topics
            counts = {summ.channels[c].topic: n
                      for c, n in summ.statistics.channel_message_counts.items()}
            assert counts["/tf_static"] == 1 and counts["/camera/calibration"] >= 1
            assert {m.name for m in r.iter_metadata()} >= {"kinefuse.session", "kinefuse.subject"}
            assert len(list(r.iter_attachments())) == 1
            total.update(counts)
    assert total["/camera/image"] == n_frames and total["/imu/torso"] == n_frames * 9


def test_rotation_by_duration(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path, segment_max_s=0.3))
    rec.start()
    t0 = time.monotonic_ns()
    for i in range(120):
        rec.write_imu(imu_sample("torso", i, t0 + i * 10_000_000))
        time.sleep(0.01)
    rec.stop()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) >= 3
    seqs = [d.seq for _, _, d in _read_dir(tmp_path)["/imu/torso"]]
    assert seqs == list(range(120))


def test_queue_overflow_is_counted_and_recorded(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path, queue_max_items=50))
    rec.start()
    t0 = time.monotonic_ns()
    sent = 5000
    accepted = sum(rec.write_imu(imu_sample("torso", i, t0 + i)) for i in range(sent))
    st = rec.stop()
    assert accepted < sent
    dropped = st.dropped["/imu/torso"]["queue_full"]
    assert accepted + dropped == sent  # nothing lost silently
    assert st.written["/imu/torso"] == accepted
    got = _read_dir(tmp_path)
    recorded_drops = sum(d.count for _, _, d in got["/dropouts"] if d.topic == "/imu/torso")
    assert recorded_drops == dropped
    assert all(d.reason == "queue_full" for _, _, d in got["/dropouts"])
    assert any("[queue_overflow]" in d.message for _, _, d in got["/diagnostics"])


class _Disk(FileSystem):
    """free_bytes under test control."""

    def __init__(self) -> None:
        self.free = 10 << 30

    def free_bytes(self, directory: Path) -> int:
        return self.free


def test_full_disk_stops_video_first_and_imu_last(tmp_path: Path) -> None:
    disk = _Disk()
    floor = 100 << 20
    rec = Recorder(_cfg(tmp_path, free_space_floor_bytes=floor, retention_interval_s=0.05,
                        resume_after_s=0.2), fs=disk)
    rec.start()
    img = cctv_frames(1, w=64, h=48)[0]
    jp = jpeg(img)
    seq = [0]

    def feed(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t = time.monotonic_ns()
            rec.write_imu(imu_sample("torso", seq[0], t))
            rec.write_frame(frame("ceiling", seq[0], t, img), jpeg_bytes=jp)
            rec.write_pose(t, {"torso": (1, 0, 0, 0)}, {"root": (0, 0, 1)})
            seq[0] += 1
            time.sleep(0.005)

    def written() -> Counter[str]:
        return Counter(rec.status().written)

    phases = []
    for free in (10 << 30, int(floor * 0.9), int(floor * 0.4), floor // 10, 10 << 30):
        disk.free = free
        time.sleep(0.15)  # let the retention check see the new level
        before = written()
        feed(0.6)
        after = written()
        phases.append({t: after[t] - before[t] for t in ("/imu/torso", "/camera/image",
                                                         "/fusion/pose")})
        phases[-1]["level"] = rec.status().level  # type: ignore[assignment]
    st = rec.stop()
    levels = [p.pop("level") for p in phases]
    assert levels == ["all", "no_video", "imu_only", "stopped", "all"]
    assert all(v > 0 for v in phases[0].values())
    assert phases[1]["/camera/image"] == 0 and phases[1]["/imu/torso"] > 0
    assert phases[1]["/fusion/pose"] > 0
    assert phases[2]["/camera/image"] == 0 and phases[2]["/fusion/pose"] == 0
    assert phases[2]["/imu/torso"] > 0
    assert all(v == 0 for v in phases[3].values())
    assert phases[4]["/camera/image"] > 0  # space back, video back
    codes = [d.code for d in rec.poll_diagnostics() if d.code.startswith("disk_level")]
    assert codes == ["disk_level_no_video", "disk_level_imu_only", "disk_level_stopped",
                     "disk_level_all"]
    assert st.dropped["/camera/image"]["disk_full"] > 0
    assert st.dropped["/imu/torso"]["disk_full"] > 0
    got = _read_dir(tmp_path)
    lost = sum(d.count for _, _, d in got["/dropouts"] if d.reason == "disk_full"
               and d.topic == "/camera/image")
    assert lost == st.dropped["/camera/image"]["disk_full"]  # written once space came back
    assert [d.seq for _, _, d in got["/imu/torso"]] == sorted(d.seq for _, _, d in
                                                              got["/imu/torso"])


class _FailingFile:
    def __init__(self, f: IO[bytes], fs: _EnospcFs) -> None:
        self._f, self._fs = f, fs

    def write(self, b: bytes) -> int:
        if self._fs.budget is not None:
            if self._fs.budget < len(b):
                raise OSError(errno.ENOSPC, "No space left on device (injected)")
            self._fs.budget -= len(b)
        return self._f.write(b)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)


class _EnospcFs(FileSystem):
    def __init__(self) -> None:
        self.budget: int | None = None

    def open_write(self, path: Path) -> IO[bytes]:
        return _FailingFile(super().open_write(path), self)  # type: ignore[return-value]


def test_injected_enospc_never_crashes_and_keeps_what_was_written(tmp_path: Path) -> None:
    fs = _EnospcFs()
    rec = Recorder(_cfg(tmp_path, resume_after_s=1000.0, chunk_size_bytes=16_000), fs=fs)
    rec.start()
    img = cctv_frames(1, w=160, h=120)[0]
    jp = jpeg(img)
    t0 = time.monotonic_ns()
    for i in range(50):
        rec.write_imu(imu_sample("torso", i, t0 + i))
        rec.write_frame(frame("ceiling", i, t0 + i, img), jpeg_bytes=jp)
    time.sleep(1.2)  # flushed and fsynced
    fs.budget = 20_000  # the disk fills up
    for i in range(50, 400):
        rec.write_imu(imu_sample("torso", i, t0 + i))
        rec.write_frame(frame("ceiling", i, t0 + i, img), jpeg_bytes=jp)
        time.sleep(0.01)
    st = rec.stop()
    assert st.level in ("imu_only", "stopped")
    codes = [d.code for d in rec.poll_diagnostics()]
    assert codes.index("disk_level_no_video") < codes.index("disk_level_imu_only")
    files = sorted(tmp_path.glob("*.mcap"))
    assert files
    for f in files:
        assert check_log(f).ok, check_log(f).problems
    seqs = [d.seq for _, _, d in _read_dir(tmp_path)["/imu/torso"]]
    assert seqs[:50] == list(range(50))  # everything before the disk filled is intact
    assert len(seqs) + sum(st.dropped["/imu/torso"].values()) == 400


def test_retention_cap_deletes_oldest_never_active(tmp_path: Path) -> None:
    cap = 600_000
    rec = Recorder(_cfg(tmp_path, total_size_cap_bytes=cap, chunk_size_bytes=32_000,
                        retention_interval_s=0.05))
    assert rec.config.effective_segment_max_bytes == cap // 4
    rec.start()
    img = cctv_frames(1, w=320, h=240)[0]
    jp = jpeg(img)
    t0 = time.monotonic_ns()
    for i in range(200):
        rec.write_frame(frame("ceiling", i, t0 + i * 40_000_000, img), jpeg_bytes=jp)
        time.sleep(0.004)
        if i % 20 == 0:
            seg = rec.status().segment
            assert seg is None or seg.exists()  # the active one is never deleted
    st = rec.stop()
    sizes = sum(p.stat().st_size for p in tmp_path.glob("*.mcap"))
    assert sizes <= cap + cap // 4 + 200_000
    deleted = [d for d in rec.poll_diagnostics() if d.code == "retention_deleted"]
    assert deleted
    kept = sorted(tmp_path.glob("*.mcap"))
    assert kept and kept[-1] == st.finished_segments[-1]  # the newest survive


def test_start_salvages_leftover_active_files(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path, chunk_size_bytes=4_000))
    rec.start()
    t0 = time.monotonic_ns()
    for i in range(2000):
        rec.write_imu(imu_sample("torso", i, t0 + i))
    rec.stop()
    f = next(tmp_path.glob("*.mcap"))
    data = f.read_bytes()
    f.unlink()
    cut = tmp_path / ("old_" + f.name + ".active")
    cut.write_bytes(data[: len(data) * 2 // 3])  # a power cut two thirds in
    rec2 = Recorder(_cfg(tmp_path))
    rec2.start()
    rec2.stop()
    assert not cut.exists()
    salvaged = tmp_path / ("old_" + f.name)
    assert check_log(salvaged).ok
    diags = [d for d in rec2.poll_diagnostics() if d.code == "salvaged"]
    assert len(diags) == 1 and "old_" in diags[0].message
    with open(salvaged, "rb") as fh:
        seqs = [d.seq for _s, _c, _m, d in make_reader(
            fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/imu/torso"])]
    assert seqs == list(range(len(seqs))) and len(seqs) > 1000


class _Dying:
    """A fake IMU driver whose read() raises after ``n`` reads."""

    def __init__(self, node: str, n: int | None) -> None:
        from drivers.base import ImuDriver

        class D(ImuDriver):
            def __init__(s) -> None:
                super().__init__(f"imu+fake://{node}")
                s.k = 0

            def _open(s) -> None:
                pass

            def _read(s, timeout: float) -> list[Any]:
                s.k += 1
                if n is not None and s.k > n:
                    raise RuntimeError("USB cable pulled")
                time.sleep(0.01)
                return [imu_sample(node, s.k, time.monotonic_ns())]

            def _close(s) -> None:
                pass

        self.driver = D()


def test_a_dying_reader_does_not_stop_the_others_and_is_logged(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path, silence_s=0.6))
    rec.start()
    stop = threading.Event()
    results: dict[str, Any] = {}
    drivers = {"torso": _Dying("torso", None), "left_forearm": _Dying("left_forearm", 10),
               "right_forearm": _Dying("right_forearm", None)}

    def run(name: str) -> None:
        results[name] = pump(drivers[name].driver, rec, stop)

    threads = [threading.Thread(target=run, args=(n,)) for n in drivers]
    for t in threads:
        t.start()
    time.sleep(2.2)
    stop.set()
    for t in threads:
        t.join()
    st = rec.stop()
    assert isinstance(results["left_forearm"], RuntimeError)
    assert results["torso"] is None and results["right_forearm"] is None
    assert st.written["/imu/left_forearm"] == 10
    assert st.written["/imu/torso"] > 60 and st.written["/imu/right_forearm"] > 60
    diags = rec.poll_diagnostics()
    assert any(d.code == "topic_silent" and "/imu/left_forearm" in d.message for d in diags)
    assert not any(d.code == "topic_silent" and "/imu/torso" in d.message for d in diags)
    got = _read_dir(tmp_path)
    assert any("USB cable pulled" in d.message for _, _, d in got["/log"])
    assert any(d.kind == "error" for _, _, d in got["/events"])


def test_writes_after_stop_are_counted_not_lost_silently(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path))
    rec.start()
    rec.stop()
    assert rec.write_imu(imu_sample("torso", 0, 1)) is False
    assert rec.status().dropped["/imu/torso"]["recorder_stopped"] == 1
    assert rec.stop().running is False  # idempotent


def test_config_errors_name_the_key() -> None:
    with pytest.raises(RecorderError, match="compression.*accepted: lz4"):
        RecorderConfig(directory=Path("."), compression="gzip")
    with pytest.raises(RecorderError, match="video_format"):
        RecorderConfig(directory=Path("."), video_format="h264")
    with pytest.raises(RecorderError, match="segment_max_s"):
        RecorderConfig(directory=Path("."), segment_max_s=0)


def test_raw_video_option(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path, video_format="raw"))
    rec.start()
    img = cctv_frames(1, w=64, h=48)[0]
    rec.write_frame(frame("ceiling", 0, 1000, img))
    rec.stop()
    got = _read_dir(tmp_path)
    assert "/camera/image" not in got
    raw = got["/camera/image_raw"][0][2]
    assert raw.encoding == "bgr8" and np.array_equal(
        np.frombuffer(raw.data, np.uint8).reshape(48, 64, 3), img)


def test_one_recorder_per_directory(tmp_path: Path) -> None:
    a = Recorder(_cfg(tmp_path))
    a.start()
    b = Recorder(_cfg(tmp_path))
    with pytest.raises(RecorderError, match="another recorder is writing"):
        b.start()
    a.stop()
    b.start()  # free again once the first one has finished
    b.stop()


def test_concurrent_producers_every_sample_accounted(tmp_path: Path) -> None:
    """Many threads writing at once, queue small enough to overflow: per topic, what is in the
    log plus what is counted as dropped is exactly what was sent, and the log has no duplicates."""
    rec = Recorder(_cfg(tmp_path, queue_max_items=300))
    rec.start()
    n = 3000

    def produce(node: str) -> None:
        t0 = time.monotonic_ns()
        for i in range(n):
            rec.write_imu(imu_sample(node, i, t0 + i))
            if i % 500 == 0:
                time.sleep(0.01)

    threads = [threading.Thread(target=produce, args=(node,)) for node in SEGMENTS]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    st = rec.stop()
    got = _read_dir(tmp_path)
    assert st.dropped_total > 0  # the queue did overflow
    for node in SEGMENTS:
        seqs = [d.seq for _, _, d in got.get(f"/imu/{node}", [])]  # a thread may lose all
        assert len(seqs) == len(set(seqs)) == st.written.get(f"/imu/{node}", 0)
        assert len(seqs) + st.dropped.get(f"/imu/{node}", {}).get("queue_full", 0) == n
    logged_drops = Counter()
    for _, _, d in got["/dropouts"]:
        logged_drops[d.topic] += d.count
    assert all(logged_drops[f"/imu/{n_}"] == st.dropped.get(f"/imu/{n_}", {}).get("queue_full", 0)
               for n_ in SEGMENTS)


def test_write_imus_batch_writes_the_records_write_imu_does(tmp_path: Path) -> None:
    """A write_imus batch gives exactly the messages of write_imu per sample (same topics,
    times, sequences, bytes, in order), through a segment rotation; a batch after stop is
    counted as dropped sample by sample."""
    samples = [imu_sample(SEGMENTS[i % 3], i // 3, 10**9 + i * 1_481_481) for i in range(3000)]
    got = []
    for way in ("single", "batch"):
        d = tmp_path / way
        d.mkdir()
        rec = Recorder(_cfg(d, segment_max_bytes=70_000, chunk_size_bytes=8_000))
        rec.start()
        rec.utc_offset_ns = 0  # both logs on the same time base
        for k in range(0, len(samples), 97):
            chunk = samples[k:k + 97]
            if way == "single":
                assert all(rec.write_imu(s) for s in chunk)
            else:
                assert rec.write_imus(chunk) == len(chunk)
                chunk.clear()  # the recorder keeps its own list
            time.sleep(0.001)
        rec.stop()
        assert len(list(d.glob("*.mcap"))) > 2  # rotated inside batches too
        out = []
        for f in sorted(d.glob("*.mcap")):
            with open(f, "rb") as fh:
                for _s, ch, msg in make_reader(fh).iter_messages():
                    if ch.topic.startswith("/imu/"):
                        out.append((ch.topic, msg.log_time, msg.publish_time, msg.sequence,
                                    msg.data))
        got.append(out)
        assert rec.status().written.get("/imu/torso") == 1000
    assert len(got[0]) == len(samples)
    assert got[0] == got[1]
    assert rec.write_imus(samples[:5]) == 0
    assert rec.status().dropped["/imu/torso"]["recorder_stopped"] == 2
    assert rec.status().dropped["/imu/left_upper_arm"]["recorder_stopped"] == 2


def _only_torso_excused(rec: Recorder, n: int, code: str, why: str) -> None:
    """After a run writing ``n`` samples each to /imu/torso (excused by ``code``) and
    /imu/left_forearm (not): all written; the forearm's silence warned, the torso's not; one
    ``code`` line naming the torso and ``why``."""
    st = rec.stop()
    assert st.written["/imu/torso"] == n and st.written["/imu/left_forearm"] == n
    diags = rec.poll_diagnostics()
    silent = [d.message for d in diags if d.code == "topic_silent"]
    assert any("/imu/left_forearm" in m for m in silent)
    assert not any("/imu/torso" in m for m in silent)
    said = [d.message for d in diags if d.code == code]
    assert len(said) == 1 and "/imu/torso" in said[0] and why in said[0]


def test_offline_topics_gaps_are_not_silence(tmp_path: Path) -> None:
    """Results written at an offline computation's pace (the demo's fusion): a gap longer than
    the silence limit is not topic_silent once the topic is named to offline_topics; the same
    gap on a topic not named is; every message is written."""
    rec = Recorder(_cfg(tmp_path, silence_s=0.3))
    rec.start()
    rec.offline_topics(["/imu/torso"], "re-processing")
    with pytest.raises(ValueError, match="reason"):
        rec.offline_topics(["/imu/torso"], "")
    for k in range(6):  # a message, then a 0.6 s pause (a slow offline step), twice the limit
        t = time.monotonic_ns()
        rec.write_imu(imu_sample("torso", k, t))
        rec.write_imu(imu_sample("left_forearm", k, t))
        time.sleep(0.6)
    _only_torso_excused(rec, 6, "offline_topics", "re-processing")


def test_sources_ended_on_purpose_are_not_silent(tmp_path: Path) -> None:
    """A capture that ends while the log stays open (the demo's fusion phase): the topics named
    to sources_ended get one info line instead of topic_silent warnings; another topic that
    stops without notice still gets its warning; the queued samples are all written."""
    rec = Recorder(_cfg(tmp_path, silence_s=0.3))
    rec.start()
    for k in range(20):
        t = time.monotonic_ns()
        rec.write_imu(imu_sample("torso", k, t))
        rec.write_imu(imu_sample("left_forearm", k, t))
        time.sleep(0.005)
    rec.sources_ended(["/imu/torso"], "capture finished")
    with pytest.raises(ValueError, match="reason"):
        rec.sources_ended(["/imu/torso"], " ")
    time.sleep(2.3)  # two of the writer's once-a-second silence checks
    _only_torso_excused(rec, 20, "sources_ended", "capture finished")
    got = _read_dir(tmp_path)
    assert any("[sources_ended]" in d.message for _, _, d in got["/diagnostics"])
