"""``cam+v4l2:///dev/v4l/by-id/usb-MACROSILICON_AV_TO_USB2.0-video-index0?fourcc=YUYV&width=720&height=576&fps=25&buffers=4&deinterlace=bob#ceiling``

A V4L2 capture device (a USB analogue-video dongle, a UVC webcam) through OpenCV's V4L2 backend.

Set-up order (what the V4L2 API requires, as OpenCV's cap_v4l.cpp applies each ``set`` at once)
    1. FOURCC (pixel format; VIDIOC_S_FMT): every format has its own list of frame sizes.
    2. width, height (VIDIOC_S_FMT again): the size must exist for that format.
    3. fps (VIDIOC_S_PARM): frame intervals are listed per format *and* size.
    4. buffer count (CAP_PROP_BUFFERSIZE -> VIDIOC_REQBUFS): buffers are requested when
       streaming starts, i.e. at the first grab, so this goes last and before any read. Few
       buffers (default 4) keep latency low; the driver drops frames when all are full, and we
       see that as a timestamp gap.
    Then everything is read back; a device that silently picked another format or size is
    reported (STATUS event, and ``kinefuse doctor`` says it), since the camera calibration
    depends on the size.

Timestamps
    ``CAP_PROP_POS_MSEC`` from the V4L2 backend is the driver's buffer timestamp
    (v4l2_buffer.timestamp). UVC and most capture drivers stamp buffers on CLOCK_MONOTONIC
    (V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC), the clock ``time.monotonic_ns()`` reads, so it is used
    as ``t_sample_ns`` directly (``t_device_ns`` keeps it too). If the value is not plausible
    on that clock (zero, or more than 5 s away from now) the driver falls back to the host
    receive time and says so once in an INFO event.

Dropped frames
    A gap between consecutive buffer timestamps of k nominal frame periods (k >= 1.5, rounded)
    counts k - 1 drops (DROPS event); ``Frame.seq`` jumps by the same amount so downstream sees
    the hole. With ``deinterlace=bob`` each frame yields two fields, seq 2n and 2n + 1.

JPEG pass-through
    With ``fourcc=MJPG`` and ``deinterlace=none`` (an MJPEG webcam or dongle), the capture is
    set to deliver the compressed buffers (CAP_PROP_CONVERT_RGB 0, before the first grab):
    each one rides along unchanged as ``Frame.jpeg`` in a
    :class:`~drivers.camera.common.JpegFrame`, whose ``image`` is decoded only when read (the
    fusion, for the frames it takes), so the recorder stores the camera's own JPEG and
    recording costs neither an encode nor a decode (``jpeg=0`` turns it off). Each buffer's
    markers are checked on read (a truncated buffer is skipped with an ERROR event); damage
    inside the compressed data only shows when the image is decoded.
    Raw formats (YUYV) are converted by OpenCV as before and carry no bytes; so do bob or
    blend fields, which are not the picture the camera sent.

Unplug and reconnect
    A failed grab closes the device (DISCONNECTED event) and ``read`` returns None while the
    driver retries with back-off (0.5, 1, 2, 5, 10 s). Use the stable name under
    /dev/v4l/by-id/ (or /dev/kinefuse-camera from systemd/99-kinefuse.rules): /dev/videoN
    numbers change when the dongle comes back on another port. :func:`stable_path` finds the
    by-id name of a /dev/videoN for the doctor's advice.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import cv2
import numpy as np

from drivers.base import CameraDriver
from drivers.camera.common import (
    DEINTERLACE_MODES,
    FIELD_ORDERS,
    PAL_FIELD_NS,
    DropCounter,
    JpegError,
    JpegFrame,
    backoff_s,
    blend,
    bob_fields,
    check_jpeg,
    opt_bool,
    opt_choice,
    opt_float,
    query,
    to_bgr,
)
from drivers.errors import DeviceNotFound, DriverError
from edge.types import DriverEvent, EventKind, Frame

CaptureFactory = Callable[[str, int], Any]
#: More than this between a buffer timestamp and now: the stamp is not on CLOCK_MONOTONIC.
PLAUSIBLE_NS = 5_000_000_000


def default_capture_factory(path: str, api: int) -> Any:
    return cv2.VideoCapture(path, api)


def fourcc_code(text: str) -> int:
    if len(text) != 4:
        raise DriverError(f"FOURCC must be four characters (YUYV, MJPG), got {text!r}")
    return int(cv2.VideoWriter.fourcc(*text))


def fourcc_text(code: float) -> str:
    c = int(code)
    return "".join(chr((c >> (8 * i)) & 0xFF) for i in range(4)) if c > 0 else "?"


def stable_path(path: str, by_id_dir: str = "/dev/v4l/by-id") -> str | None:
    """The /dev/v4l/by-id/ link that points at ``path`` (e.g. /dev/video0), if any."""
    d = Path(by_id_dir)
    if not d.is_dir():
        return None
    target = os.path.realpath(path)
    for link in sorted(d.iterdir()):
        if os.path.realpath(link) == target:
            return str(link)
    return None


@dataclass(frozen=True, slots=True)
class V4l2Uri:
    """A parsed ``cam+v4l2://`` URI (see the module docstring); raises DriverError when bad."""

    path: str
    fourcc: str = "YUYV"
    width: int = 720
    height: int = 576
    fps: float = 25.0
    buffers: int = 4
    deinterlace: str = "bob"
    field_order: str = "tff"
    name: str = "camera"
    jpeg: bool = True

    @property
    def passthrough(self) -> bool:
        """Whether the camera's JPEG buffers are kept (MJPG, no deinterlacing, jpeg=1)."""
        return self.jpeg and self.fourcc == "MJPG" and self.deinterlace == "none"

    @staticmethod
    def parse(uri: str) -> V4l2Uri:
        parts = urlsplit(uri)
        if parts.scheme.lower() != "cam+v4l2":
            raise DriverError(f"{uri!r}: not a cam+v4l2:// URI")
        path = parts.netloc + parts.path
        if not path:
            raise DriverError(f"{uri!r}: no device path (cam+v4l2:///dev/video0)")
        q = query(uri, parts.query, {"fourcc", "width", "height", "fps", "buffers",
                                     "deinterlace", "field_order", "jpeg"})
        fourcc = q.get("fourcc", "YUYV")
        fourcc_code(fourcc)
        width = int(opt_float(uri, q, "width", 720))
        height = int(opt_float(uri, q, "height", 576))
        fps = opt_float(uri, q, "fps", 25.0)
        buffers = int(opt_float(uri, q, "buffers", 4))
        if width <= 0 or height <= 0 or fps <= 0 or not 1 <= buffers <= 32:
            raise DriverError(f"{uri!r}: width/height/fps must be positive, buffers 1..32")
        return V4l2Uri(
            path=path, fourcc=fourcc, width=width, height=height, fps=fps, buffers=buffers,
            deinterlace=opt_choice(uri, q, "deinterlace", DEINTERLACE_MODES, "bob"),
            field_order=opt_choice(uri, q, "field_order", FIELD_ORDERS, "tff"),
            name=parts.fragment or "camera", jpeg=opt_bool(uri, q, "jpeg", True),
        )


@dataclass(frozen=True, slots=True)
class CaptureSettings:
    """What the device actually runs at after set-up (read back)."""

    fourcc: str
    width: int
    height: int
    fps: float
    buffers: int


def configure(cap: Any, u: V4l2Uri) -> CaptureSettings:
    """Apply the settings in the order the module docstring explains, then read them back."""
    cap.set(cv2.CAP_PROP_FOURCC, fourcc_code(u.fourcc))
    cap.set(cv2.CAP_PROP_FRAME_WIDTH, u.width)
    cap.set(cv2.CAP_PROP_FRAME_HEIGHT, u.height)
    cap.set(cv2.CAP_PROP_FPS, u.fps)
    cap.set(cv2.CAP_PROP_BUFFERSIZE, u.buffers)
    if u.passthrough:  # the MJPEG buffers as they are (decoded by us, kept for the recorder)
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
    # A dead device should fail a grab in a few frames, not after the 10 s select() default.
    cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, max(1000.0, 5000.0 / u.fps))
    return CaptureSettings(
        fourcc=fourcc_text(cap.get(cv2.CAP_PROP_FOURCC)),
        width=int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
        height=int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
        fps=float(cap.get(cv2.CAP_PROP_FPS)),
        buffers=int(cap.get(cv2.CAP_PROP_BUFFERSIZE)),
    )


class V4l2Camera(CameraDriver):
    """CameraDriver for ``cam+v4l2://`` (see the module docstring).

    ``open()`` raises DeviceNotFound naming the path (and the by-id name to use instead when the
    path is a bare /dev/videoN). ``read(timeout)`` returns a Frame, or None while the device is
    gone; it blocks for at most one frame period (or until the read timeout on a dead device).
    """

    schemes = ("cam+v4l2",)

    def __init__(self, uri: str, *, capture_factory: CaptureFactory | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep,
                 by_id_dir: str = "/dev/v4l/by-id") -> None:
        super().__init__(uri)
        self.cfg = V4l2Uri.parse(uri)
        self._factory = capture_factory or default_capture_factory
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._by_id = by_id_dir
        self._cap: Any = None
        self.settings: CaptureSettings | None = None
        self._drops = DropCounter(self.cfg.fps)
        self._pending: deque[Frame] = deque()
        self._failures = 0
        self._retry_at_ns = 0
        self._fallback_said = False

    @property
    def info(self) -> str:
        s = self.settings
        mode = f"{s.width}x{s.height} {s.fourcc} {s.fps:g} fps" if s else "not open"
        return f"V4L2 camera {self.cfg.name} at {self.cfg.path} ({mode}, " \
               f"deinterlace={self.cfg.deinterlace})"

    def _connect(self) -> None:
        cap = self._factory(self.cfg.path, cv2.CAP_V4L2)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            hint = ""
            if "/by-id/" not in self.cfg.path and "/by-path/" not in self.cfg.path:
                sp = stable_path(self.cfg.path, self._by_id)
                hint = f"; its stable name is {sp}" if sp else \
                    "; /dev/videoN numbers change on replug, prefer /dev/v4l/by-id/..."
            label = "camera" if self.cfg.name == "camera" else f"camera {self.cfg.name}"
            why = (f"there is no {self.cfg.path} (is the camera/dongle plugged in?)"
                   if not os.path.exists(self.cfg.path) else
                   f"cannot open {self.cfg.path} with V4L2 (busy in another program, not a "
                   f"capture device, or no permission: is the user in the video group?)")
            raise DeviceNotFound(f"{label}: {why}{hint}")
        try:
            self.settings = configure(cap, self.cfg)
        except cv2.error as exc:
            cap.release()
            raise DriverError(f"camera {self.cfg.name} at {self.cfg.path}: set-up failed: "
                              f"{exc}") from exc
        self._cap = cap
        self._drops.reset()
        s, u = self.settings, self.cfg
        now = self._clock_ns()
        wanted = (u.fourcc, u.width, u.height)
        if (s.fourcc, s.width, s.height) != wanted or abs(s.fps - u.fps) > 0.01:
            self._emit(DriverEvent(u.name, EventKind.STATUS, now,
                                   f"camera {u.name}: asked for {u.width}x{u.height} {u.fourcc} "
                                   f"{u.fps:g} fps, the device runs {s.width}x{s.height} "
                                   f"{s.fourcc} {s.fps:g} fps",
                                   {"asked": wanted, "got": (s.fourcc, s.width, s.height)}))
        self._emit(DriverEvent(u.name, EventKind.CONNECTED, now, self.info))

    def _open(self) -> None:
        self._connect()

    def _lost(self, why: str) -> None:
        now = self._clock_ns()
        if self._cap is not None:
            self._cap.release()
        self._cap = None
        self._failures = 0
        self._retry_at_ns = now + int(backoff_s(0) * 1e9)
        self._emit(DriverEvent(self.cfg.name, EventKind.DISCONNECTED, now,
                               f"camera {self.cfg.name} at {self.cfg.path}: {why}; "
                               f"reconnecting"))

    def _reconnect(self, timeout: float) -> None:
        now = self._clock_ns()
        if now < self._retry_at_ns:
            self._sleep(min(max(timeout, 0.0), (self._retry_at_ns - now) / 1e9))
            return
        try:
            self._connect()
            self._failures = 0
        except DriverError as exc:
            self._failures += 1
            wait = backoff_s(self._failures)
            self._retry_at_ns = self._clock_ns() + int(wait * 1e9)
            self._emit(DriverEvent(self.cfg.name, EventKind.ERROR, now,
                                   f"{exc}; next try in {wait:g} s"))

    def _read(self, timeout: float) -> Frame | None:
        if self._pending:
            return self._pending.popleft()
        if self._cap is None:
            self._reconnect(timeout)
            if self._cap is None:
                return None
        cap = self._cap
        if not cap.grab():
            self._lost("no frame (unplugged or stalled)")
            return None
        pos_ms = float(cap.get(cv2.CAP_PROP_POS_MSEC))
        ok, image = cap.retrieve()
        t_recv = self._clock_ns()
        if not ok or image is None:
            self._lost("frame could not be decoded")
            return None
        jpeg: bytes | None = None
        jpeg_hw: tuple[int, int] = (0, 0)
        if self.cfg.passthrough and image.ndim < 3 and min(image.shape) == 1:
            # a 1xN (or Nx1) byte buffer: the camera's JPEG (a backend that decoded anyway gives
            # HxWx3 and no bytes). Not decoded here: a JpegFrame decodes when its image is read
            # (the fusion), so recording an MJPEG camera costs neither encoding nor decoding.
            jpeg = image.tobytes()
            try:
                jpeg_hw = check_jpeg(jpeg)
            except JpegError as exc:
                # one corrupt (truncated) buffer: skipped (the next timestamp shows the gap)
                self._emit(DriverEvent(self.cfg.name, EventKind.ERROR, t_recv,
                                       f"camera {self.cfg.name}: an MJPEG frame of "
                                       f"{len(jpeg)} bytes is not a complete JPEG ({exc}); "
                                       "skipped"))
                return None
        t_dev = int(round(pos_ms * 1e6))
        if t_dev <= 0 or abs(t_dev - t_recv) > PLAUSIBLE_NS:
            if not self._fallback_said:
                self._fallback_said = True
                self._emit(DriverEvent(self.cfg.name, EventKind.INFO, t_recv,
                                       f"camera {self.cfg.name}: buffer timestamps "
                                       f"({pos_ms:.0f} ms) are not on CLOCK_MONOTONIC; using "
                                       f"the host receive time"))
            t_frame = t_recv
        else:
            t_frame = t_dev
        st = self._drops.push(t_frame)
        if st.dropped:
            self._emit(DriverEvent(self.cfg.name, EventKind.DROPS, t_recv,
                                   f"camera {self.cfg.name}: {st.dropped} frame(s) dropped",
                                   {"dropped": st.dropped, "total": self._drops.dropped_total}))
        if jpeg is not None:  # deinterlace none: one frame, the camera's own picture
            return JpegFrame.from_jpeg(self.cfg.name, st.seq, t_frame, t_recv, t_dev, jpeg,
                                       jpeg_hw)
        frames = make_frames(self.cfg.name, to_bgr(image), st.seq, t_frame, t_recv, t_dev,
                             self.cfg.deinterlace, self.cfg.field_order)
        self._pending.extend(frames[1:])
        return frames[0]

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def make_frames(name: str, image: np.ndarray, seq: int, t_frame_ns: int, t_recv_ns: int,
                t_device_ns: int, deinterlace: str, field_order: str) -> list[Frame]:
    """One Frame (none / blend) or two field Frames 20 ms apart (bob) from one captured frame."""
    if deinterlace == "bob":
        fields = bob_fields(image, field_order)
        return [Frame(name, 2 * seq + i, t_frame_ns + i * PAL_FIELD_NS, t_recv_ns, t_device_ns,
                      img, field=fname) for i, (fname, img) in enumerate(fields)]
    img = blend(image) if deinterlace == "blend" else image
    return [Frame(name, seq, t_frame_ns, t_recv_ns, t_device_ns, img)]
