"""``cam+file://clip.mp4?realtime=0&loop=0&deinterlace=none#ceiling``: a video file (or an image
sequence such as ``frames/%04d.jpg``) played as a camera; the tests and offline tools use it.

Relative paths are relative to the working directory (``cam+file://clip.mp4``), absolute ones
take three slashes (``cam+file:///data/clip.mp4``).

Options: ``realtime`` 1 paces frames at the file's rate on the host clock (0, the default, gives
them as fast as they decode); ``loop`` 1 starts again at the end; ``fps`` overrides a rate the
container does not know (default: the container's, else 25); ``deinterlace`` and
``field_order`` as for V4L2 (:mod:`drivers.camera.common`), default none. In real-time mode
``read(timeout)`` waits at most ``timeout`` for the next frame's time (None when it is not due
yet; that frame comes with a later read). ``jpeg`` (1, the default): an MJPEG file (FOURCC
MJPG: a .avi a capture dongle wrote, an image sequence of .jpg) without deinterlacing is read
as its JPEG packets, which ride along as :attr:`edge.types.Frame.jpeg` (the recorder stores
them without re-encoding) in a :class:`~drivers.camera.common.JpegFrame`, decoded only when
its ``image`` is read; other files, or ``jpeg=0``, are
decoded by OpenCV.

Timestamps: frame ``k`` was taken at ``k / fps`` into the file (``t_device_ns``; constant frame
rate assumed, as CCTV recorders write); ``t_sample_ns`` is that plus the host time at ``open``.
At the end ``read`` returns None, sets :attr:`FileCamera.eof` and emits one INFO event.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import cv2

from drivers.base import CameraDriver
from drivers.camera.common import (
    DEINTERLACE_MODES,
    FIELD_ORDERS,
    JpegError,
    JpegFrame,
    check_jpeg,
    opt_bool,
    opt_choice,
    opt_float,
    query,
    to_bgr,
)
from drivers.camera.v4l2 import fourcc_text, make_frames
from drivers.errors import DeviceNotFound, DriverError
from edge.types import DriverEvent, EventKind, Frame


class FileCamera(CameraDriver):
    """CameraDriver for ``cam+file://`` (see the module docstring); ``open`` raises
    DeviceNotFound naming the file when it is missing or cannot be decoded."""

    schemes = ("cam+file",)

    def __init__(self, uri: str, *, clock_ns: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        super().__init__(uri)
        parts = urlsplit(uri)
        if parts.scheme.lower() != "cam+file":
            raise DriverError(f"{uri!r}: not a cam+file:// URI")
        self.path = unquote(parts.netloc + parts.path)
        if not self.path:
            raise DriverError(f"{uri!r}: no file (cam+file://clip.mp4)")
        q = query(uri, parts.query, {"realtime", "loop", "fps", "deinterlace", "field_order",
                                     "jpeg"})
        self.realtime = opt_bool(uri, q, "realtime", False)
        self.loop = opt_bool(uri, q, "loop", False)
        self._fps_opt = opt_float(uri, q, "fps", 0.0)
        self.deinterlace = opt_choice(uri, q, "deinterlace", DEINTERLACE_MODES, "none")
        self.field_order = opt_choice(uri, q, "field_order", FIELD_ORDERS, "tff")
        self._jpeg_opt = opt_bool(uri, q, "jpeg", True)
        #: True once open() found an MJPEG file whose packets decode: frames carry Frame.jpeg
        self.jpeg_passthrough = False
        self.name = parts.fragment or Path(self.path).stem or "camera"
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._cap: Any = None
        self.fps = 25.0
        self.frame_count = 0
        self.eof = False
        self._k = 0
        self._t0 = 0
        self._pending: deque[Frame] = deque()
        self._due: Any = None  # (image, jpeg) of the next frame, read but not yet due

    @property
    def info(self) -> str:
        return f"file camera {self.name} at {self.path} ({self.fps:g} fps, " \
               f"{self.frame_count} frames, realtime={int(self.realtime)})"

    def _open(self) -> None:
        cap = cv2.VideoCapture(self.path)
        if not cap.isOpened():
            cap.release()
            exists = "exists but cannot be decoded" if Path(self.path).exists() else \
                "does not exist"
            raise DeviceNotFound(f"camera {self.name}: {self.path} {exists}")
        self._cap = cap
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = self._fps_opt or (fps if 0.0 < fps < 1000.0 else 25.0)
        self.frame_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.jpeg_passthrough = False
        if self._jpeg_opt and self.deinterlace == "none" and \
                fourcc_text(cap.get(cv2.CAP_PROP_FOURCC)) == "MJPG":
            self._try_passthrough()  # (after the counts: raw mode does not know them)
        self._t0 = self._clock_ns()
        self._emit(DriverEvent(self.name, EventKind.CONNECTED, self._t0, self.info))

    def _read(self, timeout: float) -> Frame | None:
        if self._pending:
            return self._pending.popleft()
        if self._due is None:
            if self.eof:
                self._sleep(min(max(timeout, 0.0), 0.05))
                return None
            ok, got = self._grab_one()
            if not ok and self.loop and self._k > 0:
                self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, got = self._grab_one()
            if not ok or got is None:
                self.eof = True
                self._emit(DriverEvent(self.name, EventKind.INFO, self._clock_ns(),
                                       f"camera {self.name}: end of {self.path} after {self._k} "
                                       f"frames"))
                return None
            self._due = got
        t_dev = int(round(self._k * 1e9 / self.fps))
        t_sample = self._t0 + t_dev
        if self.realtime:
            # Never block past the caller's timeout: the decoded frame waits in _due for its
            # time and the next read gives it (a reader must stay responsive to stop/close).
            wait = (t_sample - self._clock_ns()) / 1e9
            if wait > timeout:
                self._sleep(max(timeout, 0.0))
                return None
            if wait > 0:
                self._sleep(wait)
        (image, jpeg), self._due = self._due, None
        if jpeg is not None:  # deinterlace none: one frame, the file's own picture
            frames: list[Frame] = [JpegFrame.from_jpeg(self.name, self._k, t_sample,
                                                       self._clock_ns(), t_dev, jpeg, image)]
        else:
            frames = make_frames(self.name, to_bgr(image), self._k, t_sample, self._clock_ns(),
                                 t_dev, self.deinterlace, self.field_order)
        self._k += 1
        self._pending.extend(frames[1:])
        return frames[0]

    def _try_passthrough(self) -> None:
        """Switch the capture to raw packets (FFmpeg's CAP_PROP_FORMAT -1) when its first
        packet is a JPEG that decodes (some AVI MJPEG omits the Huffman tables libjpeg needs:
        then stay with OpenCV's own decoding), and rewind."""
        cap = self._cap
        if not cap.set(cv2.CAP_PROP_FORMAT, -1):
            return
        ok, buf = cap.read()
        good = ok and buf is not None and buf.size > 2 and bytes(buf.ravel()[:2]) == b"\xff\xd8" \
            and cv2.imdecode(buf, cv2.IMREAD_COLOR) is not None
        cap.release()
        cap = cv2.VideoCapture(self.path)
        if good:
            cap.set(cv2.CAP_PROP_FORMAT, -1)
        self._cap = cap
        self.jpeg_passthrough = bool(good)

    def _grab_one(self) -> tuple[bool, Any]:
        """(ok, (image, None)) of the next frame, or in pass-through (ok, ((height, width),
        jpeg bytes)): not decoded (the JpegFrame decodes when its image is read); a packet
        that is not a complete JPEG ends the file as an undecodable frame does."""
        ok, data = self._cap.read()
        if not ok or data is None:
            return False, None
        if not self.jpeg_passthrough:
            return True, (data, None)
        jpeg = data.tobytes()
        try:
            hw = check_jpeg(jpeg)
        except JpegError:
            return False, None
        return True, (hw, jpeg)

    def _close(self) -> None:
        self._due = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None
