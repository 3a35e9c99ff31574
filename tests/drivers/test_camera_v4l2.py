"""V4L2 camera driver against a fake OpenCV capture (no video device exists here)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.camera.common import DropCounter, JpegFrame, blend, bob_fields
from drivers.camera.v4l2 import V4l2Camera, V4l2Uri, fourcc_code, stable_path
from drivers.errors import DeviceNotFound, DriverError
from drivers.registry import open_camera
from drivers.sim.fake_i2c import ManualClock
from edge.types import EventKind

H, W = 576, 720


def comb(top: int, bottom: int) -> np.ndarray:
    img = np.empty((H, W, 3), np.uint8)
    img[0::2] = top
    img[1::2] = bottom
    return img


class FakeCapture:
    """Stands in for cv2.VideoCapture(path, CAP_V4L2): records set() order, replays frames.
    ``frames`` items are (buffer time in ms, image) or None for 'grab fails here'."""

    def __init__(self, frames: list[tuple[float, np.ndarray] | None], *, opened: bool = True,
                 actual: dict[int, float] | None = None) -> None:
        self.frames = frames
        self.opened = opened
        self.actual = actual or {}
        self.props: dict[int, float] = {}
        self.sets: list[int] = []
        self.grabs = 0
        self.sets_before_first_grab: list[int] | None = None
        self.released = False
        self._i = 0
        self._pos = 0.0
        self._img: np.ndarray | None = None

    def isOpened(self) -> bool:  # noqa: N802 (OpenCV's name)
        return self.opened

    def set(self, prop: int, value: float) -> bool:
        self.sets.append(prop)
        self.props[prop] = self.actual.get(prop, value)
        return True

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self._pos
        return float(self.props.get(prop, 0.0))

    def grab(self) -> bool:
        if self.sets_before_first_grab is None:
            self.sets_before_first_grab = list(self.sets)
        self.grabs += 1
        if self._i >= len(self.frames) or self.frames[self._i] is None:
            self._i += 1
            return False
        self._pos, self._img = self.frames[self._i]  # type: ignore[misc]
        self._i += 1
        return True

    def retrieve(self) -> tuple[bool, np.ndarray | None]:
        return self._img is not None, self._img

    def release(self) -> None:
        self.released = True


def _cam(caps: list[FakeCapture], clk: ManualClock, uri: str = "cam+v4l2:///dev/video0",
         **kw: object) -> tuple[V4l2Camera, list[str]]:
    paths: list[str] = []
    it = iter(caps)

    def factory(path: str, api: int) -> FakeCapture:
        assert api == cv2.CAP_V4L2
        paths.append(path)
        return next(it)

    return V4l2Camera(uri, capture_factory=factory, clock_ns=clk.now_ns, sleep=clk.sleep,
                      **kw), paths  # type: ignore[arg-type]


def test_uri_defaults_and_errors() -> None:
    u = V4l2Uri.parse("cam+v4l2:///dev/v4l/by-id/usb-X-video-index0#ceiling")
    assert (u.path, u.fourcc, u.width, u.height, u.fps, u.buffers, u.deinterlace, u.name) == (
        "/dev/v4l/by-id/usb-X-video-index0", "YUYV", 720, 576, 25.0, 4, "bob", "ceiling")
    for bad, msg in [("cam+v4l2://", "no device path"),
                     ("cam+v4l2:///dev/video0?fourcc=YUY", "four characters"),
                     ("cam+v4l2:///dev/video0?deinterlace=yadif", "accepted: none, bob, blend"),
                     ("cam+v4l2:///dev/video0?buffers=0", "buffers 1..32"),
                     ("cam+v4l2:///dev/video0?exposure=3", "unknown option")]:
        with pytest.raises(DriverError, match=msg):
            V4l2Uri.parse(bad)
    assert isinstance(open_camera("cam+v4l2:///dev/video0"), V4l2Camera)


def test_settings_go_in_order_before_streaming_and_bob_gives_two_fields() -> None:
    clk = ManualClock(start_ns=50_000_000_000)
    t0_ms = clk.now_ns() / 1e6
    cap = FakeCapture([(t0_ms + 40.0 * k, comb(100, 200)) for k in range(3)])
    cam, paths = _cam([cap], clk)
    cam.open()
    order = [cv2.CAP_PROP_FOURCC, cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT,
             cv2.CAP_PROP_FPS, cv2.CAP_PROP_BUFFERSIZE]
    assert cap.sets[:5] == order
    assert cap.props[cv2.CAP_PROP_FOURCC] == fourcc_code("YUYV")
    frames = [cam.read(1.0) for _ in range(6)]
    assert cap.sets_before_first_grab is not None
    assert cap.sets_before_first_grab[:5] == order  # the buffer count was set before streaming
    assert [f.field for f in frames if f] == ["top", "bottom"] * 3
    assert [f.seq for f in frames if f] == list(range(6))
    t = [f.t_sample_ns for f in frames if f]
    assert t[0] == int(round(t0_ms * 1e6))  # the buffer time on CLOCK_MONOTONIC, as is
    assert np.diff(t).tolist() == [20_000_000, 20_000_000] * 2 + [20_000_000]
    top, bottom = frames[0], frames[1]
    assert top is not None and bottom is not None
    assert top.image.shape == (H, W, 3) and top.image.dtype == np.uint8
    assert np.all(top.image == 100)  # even lines only, line-doubled
    assert np.all(bottom.image[1:] == 200)
    assert "720x576 YUYV 25 fps" in cam.info


def test_field_order_and_blend() -> None:
    f = comb(10, 30)
    names = [n for n, _ in bob_fields(f, "bff")]
    assert names == ["bottom", "top"]
    assert np.all(blend(f)[:-1] == 20)
    grad = np.repeat(np.arange(H, dtype=np.uint8)[:, None], W, axis=1)[..., None].repeat(3, 2)
    _, bot = bob_fields(grad)[1]
    # the bottom field's line y/2 sat on sensor line y + 1: interpolated values are in between
    assert np.allclose(bot[2:250, 0, 0].astype(int), np.arange(2, 250), atol=1)


def test_timestamp_gaps_count_dropped_frames() -> None:
    clk = ManualClock(start_ns=50_000_000_000)
    t0 = clk.now_ns() / 1e6
    times = [t0, t0 + 40, t0 + 80, t0 + 200, t0 + 241]  # two frames missing, then jitter
    cap = FakeCapture([(t, comb(0, 0)) for t in times])
    cam, _ = _cam([cap], clk, "cam+v4l2:///dev/video0?deinterlace=none")
    cam.open()
    frames = [cam.read(1.0) for _ in range(5)]
    assert [f.seq for f in frames if f] == [0, 1, 2, 5, 6]
    drops = [e for e in cam.poll_events() if e.kind is EventKind.DROPS]
    assert len(drops) == 1 and drops[0].data["dropped"] == 2
    d = DropCounter(25.0)
    assert [d.push(int(t * 1e6)).dropped for t in (0, 40, 95, 120)] == [0, 0, 0, 0]


def test_implausible_buffer_times_fall_back_to_host_time_once() -> None:
    clk = ManualClock(start_ns=50_000_000_000)
    cap = FakeCapture([(0.0, comb(0, 0)), (1e9, comb(0, 0))])  # zero, then another clock
    cam, _ = _cam([cap], clk, "cam+v4l2:///dev/video0?deinterlace=blend")
    cam.open()
    a = cam.read(1.0)
    clk.sleep(0.04)
    b = cam.read(1.0)
    assert a is not None and b is not None
    assert a.t_sample_ns == 50_000_000_000 and b.t_sample_ns == 50_040_000_000
    assert a.field == "frame"
    infos = [e for e in cam.poll_events() if e.kind is EventKind.INFO]
    assert len(infos) == 1 and "not on CLOCK_MONOTONIC" in infos[0].message


def test_unplug_reconnects_with_backoff_on_the_same_stable_path() -> None:
    clk = ManualClock(start_ns=50_000_000_000)
    t0 = clk.now_ns() / 1e6
    first = FakeCapture([(t0, comb(1, 1)), (t0 + 40, comb(1, 1)), None])
    gone = FakeCapture([], opened=False)
    back = FakeCapture([(t0 + 5000 + 40 * k, comb(2, 2)) for k in range(3)])
    uri = "cam+v4l2:///dev/v4l/by-id/usb-dongle-video-index0?deinterlace=none#cctv"
    cam, paths = _cam([first, gone, back], clk, uri)
    cam.open()
    assert cam.read(1.0) is not None and cam.read(1.0) is not None
    assert cam.read(1.0) is None and first.released
    ev = cam.poll_events()
    assert any(e.kind is EventKind.DISCONNECTED and "cctv" in e.message for e in ev)
    got = None
    for _ in range(20):
        got = cam.read(0.5)
        if got is not None:
            break
    assert got is not None and int(got.image[0, 0, 0]) == 2
    kinds = [e.kind for e in cam.poll_events()]
    assert EventKind.DROPS not in kinds
    assert EventKind.ERROR in kinds and EventKind.CONNECTED in kinds
    assert set(paths) == {"/dev/v4l/by-id/usb-dongle-video-index0"}
    # seq goes on across the outage, but the outage is not counted as dropped frames
    assert got.seq == 2


def test_device_that_picks_another_mode_is_reported() -> None:
    clk = ManualClock()
    cap = FakeCapture([], actual={cv2.CAP_PROP_FRAME_WIDTH: 640, cv2.CAP_PROP_FRAME_HEIGHT: 480})
    cam, _ = _cam([cap], clk)
    cam.open()
    st = [e for e in cam.poll_events() if e.kind is EventKind.STATUS]
    assert st and "device runs 640x480 YUYV" in st[0].message


def test_open_failure_names_the_path_and_the_stable_name(tmp_path: Path) -> None:
    dev = tmp_path / "video0"
    dev.write_text("")
    by_id = tmp_path / "by-id"
    by_id.mkdir()
    os.symlink(dev, by_id / "usb-MACROSILICON_AV_TO_USB2.0-video-index0")
    clk = ManualClock()
    cam, _ = _cam([FakeCapture([], opened=False)], clk, f"cam+v4l2://{dev}",
                  by_id_dir=str(by_id))
    with pytest.raises(DeviceNotFound) as e:
        cam.open()
    name = "usb-MACROSILICON_AV_TO_USB2.0-video-index0"
    assert str(dev) in str(e.value) and name in str(e.value)
    assert stable_path(str(dev), str(by_id)) == str(by_id / name)


@pytest.mark.parametrize("h", [576, 575, 7, 2])
def test_bob_fields_equal_linear_resampling_of_each_field(h: int) -> None:
    """Row y of a field image samples field row (y - shift) / 2 (shift 0 top, 1 bottom),
    linearly, replicated at the edges: the same as cv2.remap with those coordinates."""
    frame = np.random.default_rng(h).integers(0, 256, (h, 40, 3), dtype=np.uint8)
    fields = dict(bob_fields(frame))
    for name, shift in (("top", 0), ("bottom", 1)):
        fld = frame[shift::2]
        ys = np.clip((np.arange(h, dtype=np.float32) - shift) / 2, 0, fld.shape[0] - 1)
        my = np.repeat(ys[:, None], 40, 1)
        mx = np.repeat(np.arange(40, dtype=np.float32)[None, :], h, 0)
        ref = cv2.remap(fld, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        assert fields[name].shape == frame.shape
        assert np.abs(fields[name].astype(int) - ref.astype(int)).max() <= 1


def test_mjpeg_buffers_pass_through_as_frame_jpeg() -> None:
    """fourcc=MJPG, deinterlace=none: CONVERT_RGB off before streaming, the camera's buffer is
    kept byte for byte as Frame.jpeg and decoded only when its image is read (the same pixels
    as decoding the buffer); a corrupt buffer and a truncated one (no EOI) are skipped with an
    ERROR event; YUYV (or jpeg=0) carries no bytes."""
    clk = ManualClock(start_ns=50_000_000_000)
    t0_ms = clk.now_ns() / 1e6
    ok, buf = cv2.imencode(".jpg", comb(90, 90))
    assert ok
    raw = buf.reshape(1, -1)  # what OpenCV's V4L2 backend retrieves with CONVERT_RGB 0
    bad = np.frombuffer(b"\xff\xd8 not a jpeg", np.uint8).reshape(1, -1)
    cut = raw[:, : raw.shape[1] // 2]  # a capture cut short
    cap = FakeCapture([(t0_ms, raw), (t0_ms + 40.0, bad), (t0_ms + 80.0, cut),
                       (t0_ms + 120.0, raw)])
    cam, _ = _cam([cap], clk, "cam+v4l2:///dev/video0?fourcc=MJPG&deinterlace=none")
    cam.open()
    f = cam.read(0.1)
    assert cap.sets_before_first_grab is not None
    assert cv2.CAP_PROP_CONVERT_RGB in cap.sets_before_first_grab
    assert cap.props[cv2.CAP_PROP_CONVERT_RGB] == 0
    assert f is not None and f.jpeg == buf.tobytes()
    assert isinstance(f, JpegFrame) and not f.decoded  # nothing decoded on read
    assert f.height_width == (H, W)
    assert np.array_equal(f.image, cv2.imdecode(buf, cv2.IMREAD_COLOR))
    assert f.decoded and f.image is f.image  # decoded once, kept
    for _ in range(2):
        assert cam.read(0.1) is None  # the corrupt one, the truncated one
    errors = [e for e in cam.poll_events() if e.kind is EventKind.ERROR]
    assert len(errors) == 2 and all("not a complete JPEG" in e.message for e in errors)
    f3 = cam.read(0.1)
    assert f3 is not None and f3.jpeg == buf.tobytes() and f3.seq == f.seq + 3
    cam.close()
    for uri in ("cam+v4l2:///dev/video0?deinterlace=none",
                "cam+v4l2:///dev/video0?fourcc=MJPG&deinterlace=none&jpeg=0"):
        cap2 = FakeCapture([(t0_ms + 120.0, comb(90, 90))])
        cam2, _ = _cam([cap2], clk, uri)
        cam2.open()
        g = cam2.read(0.1)
        assert g is not None and g.jpeg is None
        assert cv2.CAP_PROP_CONVERT_RGB not in cap2.sets
        cam2.close()
