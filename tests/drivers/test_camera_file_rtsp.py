"""File and RTSP cameras: a real file through OpenCV, and RTSP through a fake FFmpeg capture."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera.file import FileCamera
from drivers.camera.rtsp import RtspCamera, redact, split_uri
from drivers.errors import DeviceNotFound, DriverError
from drivers.registry import open_camera
from drivers.sim.fake_i2c import ManualClock
from edge.types import EventKind


@pytest.fixture
def clip(tmp_path: Path) -> Path:
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 25.0, (160, 120))
    assert w.isOpened()
    for k in range(10):
        img = np.full((120, 160, 3), 20 * k, np.uint8)
        w.write(img)
    w.release()
    return path


def test_file_camera_plays_every_frame_with_file_times(clip: Path) -> None:
    clk = ManualClock()
    cam = FileCamera(f"cam+file://{clip}#cctv", clock_ns=clk.now_ns, sleep=clk.sleep)
    cam.open()
    frames = []
    while (f := cam.read(0.1)) is not None:
        frames.append(f)
    assert len(frames) == 10 and cam.eof
    assert [f.seq for f in frames] == list(range(10))
    assert [f.t_device_ns for f in frames] == [k * 40_000_000 for k in range(10)]
    assert all(f.t_sample_ns == clk.now_ns() + f.t_device_ns for f in frames)  # realtime=0
    means = [float(f.image.mean()) for f in frames]
    assert np.allclose(means, [20 * k for k in range(10)], atol=3)  # MJPEG is lossy
    assert frames[0].image.shape == (120, 160, 3) and frames[0].camera == "cctv"
    assert any(e.kind is EventKind.INFO and "end of" in e.message for e in cam.poll_events())
    cam.close()


def test_file_camera_realtime_loop_and_bob(clip: Path) -> None:
    clk = ManualClock()
    t0 = clk.now_ns()
    cam = FileCamera(f"cam+file://{clip}?realtime=1&loop=1&deinterlace=bob",
                     clock_ns=clk.now_ns, sleep=clk.sleep)
    cam.open()
    frames = [cam.read(0.1) for _ in range(24)]  # 12 frames = two fields each, past the end
    assert all(f is not None for f in frames)
    assert clk.now_ns() - t0 == pytest.approx(11 * 40e6, abs=1e6)  # paced at 25 fps
    assert [f.field for f in frames[:4] if f] == ["top", "bottom", "top", "bottom"]
    assert frames[20] is not None and frames[20].seq == 20  # frame 10 is the first again
    assert float(frames[20].image.mean()) == pytest.approx(0, abs=3)


def test_file_camera_errors(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFound, match="does not exist"):
        FileCamera(f"cam+file://{tmp_path}/nope.mp4").open()
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video")
    with pytest.raises(DeviceNotFound, match="cannot be decoded"):
        FileCamera(f"cam+file://{bad}").open()
    with pytest.raises(DriverError, match="unknown option"):
        FileCamera("cam+file://x.mp4?speed=2")
    assert isinstance(open_camera("cam+file://clip.mp4"), FileCamera)


class FakeStream:
    def __init__(self, n: int, start_ms: float = 0.0, gap_at: int | None = None) -> None:
        self.n, self.k, self.start, self.gap_at = n, 0, start_ms, gap_at
        self.pos = 0.0
        self.released = False

    def isOpened(self) -> bool:  # noqa: N802
        return True

    def read(self) -> tuple[bool, np.ndarray | None]:
        if self.k >= self.n:
            return False, None
        time.sleep(0.002)
        skip = 3 if self.gap_at is not None and self.k >= self.gap_at else 0
        self.pos = self.start + 40.0 * (self.k + skip)
        self.k += 1
        return True, np.full((48, 64, 3), self.k, np.uint8)

    def get(self, prop: int) -> float:
        return self.pos if prop == cv2.CAP_PROP_POS_MSEC else 0.0

    def release(self) -> None:
        self.released = True


def test_rtsp_url_options_and_redaction() -> None:
    url, ours, name = split_uri(
        "cam+rtsp://admin:s3cret@10.0.0.5:554/Streaming/Channels/101?channel=1&transport=udp"
        "&latency_ms=80#ceiling")
    assert url == "rtsp://admin:s3cret@10.0.0.5:554/Streaming/Channels/101?channel=1"
    assert ours == {"transport": "udp", "latency_ms": "80"} and name == "ceiling"
    assert redact(url) == "rtsp://admin:***@10.0.0.5:554/Streaming/Channels/101?channel=1"
    with pytest.raises(DriverError, match="no host"):
        split_uri("cam+rtsp:///x")


def test_rtsp_streams_counts_gaps_and_reconnects() -> None:
    streams = [FakeStream(6, gap_at=4), FakeStream(5, start_ms=90_000.0)]
    calls: list[tuple[str, int, list[int]]] = []

    def factory(url: str, api: int, params: list[int]) -> FakeStream:
        calls.append((url, api, params))
        return streams[min(len(calls) - 1, 1)] if len(calls) <= 2 else FakeStream(0)

    cam = RtspCamera("cam+rtsp://u:p@cam.local/live?latency_ms=100&queue=50#ip",
                     capture_factory=factory)
    assert "u:***@cam.local" in cam.info
    cam.open()
    frames = []
    deadline = time.monotonic() + 5.0
    while len(frames) < 11 and time.monotonic() < deadline:
        f = cam.read(0.2)
        if f is not None:
            frames.append(f)
    cam.close()
    assert len(frames) == 11
    assert calls[0][0] == "rtsp://u:p@cam.local/live" and calls[0][1] == cv2.CAP_FFMPEG
    assert cv2.CAP_PROP_OPEN_TIMEOUT_MSEC in calls[0][2]
    assert all(f.t_recv_ns - f.t_sample_ns == 100_000_000 for f in frames)
    assert [f.t_device_ns for f in frames[:6]] == [int(40e6 * k) for k in (0, 1, 2, 3, 7, 8)]
    assert [f.seq for f in frames[:6]] == [0, 1, 2, 3, 7, 8]
    ev = cam.poll_events()
    kinds = [e.kind for e in ev]
    assert kinds.count(EventKind.CONNECTED) >= 2 and EventKind.DISCONNECTED in kinds
    assert [e.data["dropped"] for e in ev if e.kind is EventKind.DROPS] == [3]
    assert streams[0].released


def test_file_camera_realtime_read_honours_the_timeout(clip: Path) -> None:
    """realtime=1: a read never sleeps past its timeout; the frame not yet due is kept and
    handed over, in order and on time, by the read that reaches its time."""
    clk = ManualClock()
    t0 = clk.now_ns()
    cam = FileCamera(f"cam+file://{clip}?realtime=1", clock_ns=clk.now_ns, sleep=clk.sleep)
    cam.open()
    first = cam.read(0.005)
    assert first is not None and first.seq == 0  # due at open
    waits = []
    got = []
    for _ in range(40):
        before = clk.now_ns()
        f = cam.read(0.005)
        waits.append(clk.now_ns() - before)
        if f is not None:
            got.append(f)
            if f.seq == 3:
                break
    assert max(waits) <= 5_000_000 + 1  # 5 ms timeout, although frames are 40 ms apart
    assert [f.seq for f in got] == [1, 2, 3]
    assert clk.now_ns() - t0 == pytest.approx(3 * 40e6, abs=5e6)
    assert all(f.t_sample_ns == t0 + f.t_device_ns for f in got)
    cam.close()


def test_file_camera_mjpeg_passes_the_files_jpeg_through(clip: Path) -> None:
    """An MJPEG .avi: every frame carries the file's own JPEG packet (Frame.jpeg), which decodes
    to the frame's image; with jpeg=0, or when deinterlacing, no bytes ride along."""
    clk = ManualClock()
    cam = FileCamera(f"cam+file://{clip}?loop=1", clock_ns=clk.now_ns, sleep=clk.sleep)
    cam.open()
    assert cam.jpeg_passthrough
    frames = [cam.read(0.1) for _ in range(12)]  # past the end: the loop rewinds raw packets
    assert all(f is not None and f.jpeg is not None for f in frames)
    for k, f in enumerate(frames):
        assert f is not None and f.jpeg is not None and f.jpeg[:2] == b"\xff\xd8"
        dec = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert np.array_equal(dec, f.image)
        assert float(f.image.mean()) == pytest.approx(20 * (k % 10), abs=3)
    cam.close()
    for uri in (f"cam+file://{clip}?jpeg=0", f"cam+file://{clip}?deinterlace=bob"):
        other = FileCamera(uri, clock_ns=clk.now_ns, sleep=clk.sleep)
        other.open()
        f = other.read(0.1)
        assert not other.jpeg_passthrough and f is not None and f.jpeg is None
        other.close()
