"""``cam+rtsp://user:pass@192.168.1.64:554/Streaming/Channels/101?transport=tcp&latency_ms=120#ceiling``

An IP camera through OpenCV's FFmpeg backend, read by a background thread so the stream is
drained continuously (an undrained RTSP socket stalls the camera or piles up seconds of latency).

* The URL handed to FFmpeg is the URI with ``cam+`` removed and our options taken out of the
  query (any other query keys belong to the camera and stay).
* ``transport=tcp`` (default) or ``udp``: FFmpeg's ``rtsp_transport``, passed through
  OPENCV_FFMPEG_CAPTURE_OPTIONS, which OpenCV reads when a capture opens (process-wide; every
  RTSP camera of one process uses one transport).
* ``open_timeout_ms`` / ``read_timeout_ms`` (default 5000 / 3000) bound a dead camera.
* Only the newest ``queue`` frames (default 2) are kept; older ones are counted as dropped.
* Timestamps: the stream's presentation time (CAP_PROP_POS_MSEC) is the camera's own clock and
  goes in ``t_device_ns``; ``t_sample_ns`` is the host time the frame was decoded minus
  ``latency_ms`` (the camera's encode + network delay, measured once, e.g. by filming a clock;
  default 0). Drops are counted from gaps in presentation time and from the queue.
* A failed read closes the stream (DISCONNECTED) and the thread reopens it with back-off
  (0.5, 1, 2, 5, 10 s); ``read`` returns None meanwhile.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

import cv2

from drivers.base import CameraDriver
from drivers.camera.common import (
    DEINTERLACE_MODES,
    FIELD_ORDERS,
    DropCounter,
    backoff_s,
    opt_choice,
    opt_float,
    to_bgr,
)
from drivers.camera.v4l2 import make_frames
from drivers.errors import DriverError
from edge.types import DriverEvent, EventKind, Frame

OURS = {"transport", "latency_ms", "open_timeout_ms", "read_timeout_ms", "queue", "fps",
        "deinterlace", "field_order"}
CaptureFactory = Callable[[str, int, list[int]], Any]


def default_capture_factory(url: str, api: int, params: list[int]) -> Any:
    return cv2.VideoCapture(url, api, params)


def split_uri(uri: str) -> tuple[str, dict[str, str], str]:
    """(FFmpeg URL, our options, camera name) from a ``cam+rtsp://`` URI."""
    parts = urlsplit(uri)
    if parts.scheme.lower() != "cam+rtsp":
        raise DriverError(f"{uri!r}: not a cam+rtsp:// URI")
    if not parts.netloc:
        raise DriverError(f"{uri!r}: no host (cam+rtsp://host:554/stream)")
    ours: dict[str, str] = {}
    theirs: list[tuple[str, str]] = []
    for k, v in parse_qsl(parts.query, keep_blank_values=True):
        if k in OURS:
            ours[k] = v
        else:
            theirs.append((k, v))
    url = urlunsplit(("rtsp", parts.netloc, parts.path, urlencode(theirs), ""))
    return url, ours, parts.fragment or "camera"


def redact(url: str) -> str:
    """The URL without its password, for messages and logs."""
    p = urlsplit(url)
    if p.password is None:
        return url
    host = p.hostname or ""
    netloc = f"{p.username}:***@{host}" + (f":{p.port}" if p.port else "")
    return urlunsplit((p.scheme, netloc, p.path, p.query, ""))


class RtspCamera(CameraDriver):
    """CameraDriver for ``cam+rtsp://`` (see the module docstring). ``open`` starts the reader
    thread and waits up to ``open_timeout_ms`` for the first connection; a camera that is not
    there yet is not an error (it is retried), only a malformed URI is."""

    schemes = ("cam+rtsp",)

    def __init__(self, uri: str, *, capture_factory: CaptureFactory | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        super().__init__(uri)
        self.url, q, self.name = split_uri(uri)
        self.transport = opt_choice(uri, q, "transport", ("tcp", "udp"), "tcp")
        self.latency_ns = int(opt_float(uri, q, "latency_ms", 0.0) * 1e6)
        self.open_timeout_ms = int(opt_float(uri, q, "open_timeout_ms", 5000))
        self.read_timeout_ms = int(opt_float(uri, q, "read_timeout_ms", 3000))
        self.queue_len = int(opt_float(uri, q, "queue", 2))
        self.fps = opt_float(uri, q, "fps", 25.0)
        self.deinterlace = opt_choice(uri, q, "deinterlace", DEINTERLACE_MODES, "none")
        self.field_order = opt_choice(uri, q, "field_order", FIELD_ORDERS, "tff")
        if self.queue_len < 1 or self.fps <= 0:
            raise DriverError(f"{uri!r}: queue must be >= 1 and fps > 0")
        self._factory = capture_factory or default_capture_factory
        self._clock_ns = clock_ns
        self._q: queue.Queue[Frame] = queue.Queue()
        self._pending: deque[Frame] = deque()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._thread: threading.Thread | None = None
        self._drops = DropCounter(self.fps)
        self.queue_dropped = 0

    @property
    def info(self) -> str:
        return f"RTSP camera {self.name} at {redact(self.url)} ({self.transport})"

    def _open(self) -> None:
        os.environ.setdefault("OPENCV_FFMPEG_CAPTURE_OPTIONS", f"rtsp_transport;{self.transport}")
        self._thread = threading.Thread(target=self._run, name=f"rtsp-{self.name}", daemon=True)
        self._thread.start()
        self._connected.wait(self.open_timeout_ms / 1e3)

    def _connect(self) -> Any:
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, self.open_timeout_ms,
                  cv2.CAP_PROP_READ_TIMEOUT_MSEC, self.read_timeout_ms]
        cap = self._factory(self.url, cv2.CAP_FFMPEG, params)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            return None
        return cap

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            cap = self._connect()
            if cap is None:
                wait = backoff_s(failures)
                failures += 1
                self._emit(DriverEvent(self.name, EventKind.ERROR, self._clock_ns(),
                                       f"camera {self.name}: cannot open {redact(self.url)} "
                                       f"(camera off, wrong address/credentials, or network); "
                                       f"next try in {wait:g} s"))
                self._stop.wait(wait)
                continue
            failures = 0
            self._drops.reset()
            self._connected.set()
            self._emit(DriverEvent(self.name, EventKind.CONNECTED, self._clock_ns(), self.info))
            try:
                self._pump(cap)
            finally:
                cap.release()
                self._connected.clear()
            if not self._stop.is_set():
                self._emit(DriverEvent(self.name, EventKind.DISCONNECTED, self._clock_ns(),
                                       f"camera {self.name}: stream from {redact(self.url)} "
                                       f"stopped; reconnecting"))
                self._stop.wait(backoff_s(0))

    def _pump(self, cap: Any) -> None:
        while not self._stop.is_set():
            ok, image = cap.read()
            t_recv = self._clock_ns()
            if not ok or image is None:
                return
            t_dev = int(round(float(cap.get(cv2.CAP_PROP_POS_MSEC)) * 1e6))
            st = self._drops.push(t_dev)
            if st.dropped:
                self._emit(DriverEvent(self.name, EventKind.DROPS, t_recv,
                                       f"camera {self.name}: {st.dropped} frame(s) missing "
                                       f"in the stream", {"dropped": st.dropped}))
            for f in make_frames(self.name, to_bgr(image), st.seq, t_recv - self.latency_ns,
                                 t_recv, t_dev, self.deinterlace, self.field_order):
                self._q.put(f)
            while self._q.qsize() > self.queue_len * (2 if self.deinterlace == "bob" else 1):
                try:
                    self._q.get_nowait()
                    self.queue_dropped += 1
                except queue.Empty:
                    break

    def _read(self, timeout: float) -> Frame | None:
        if self._pending:
            return self._pending.popleft()
        try:
            return self._q.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            return None

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=max(2.0, self.read_timeout_ms / 1e3 + 1.0))
