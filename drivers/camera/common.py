"""Pieces every camera backend shares: URI options, deinterlacing, drop detection, back-off.

All pure (arrays and explicit times in, values out); the backends are the I/O shells.

Deinterlacing 576i (PAL: 50 fields/s, two fields per 40 ms frame, 20 ms apart)
    ``bob``   each field becomes its own image (its lines, line-doubled back to full height
              by linear interpolation), stamped 20 ms apart: Frame.field = "top" / "bottom".
              The motion inside a frame is no longer smeared across comb teeth and the trackers
              get 50 images/s. ``field_order`` says which field was exposed first: ``tff``
              (top field first, the usual order of analogue capture dongles) or ``bff``.
    ``blend`` one image per frame, each line the mean of itself and the next line: no combing,
              half the vertical motion resolution, 25 images/s.
    ``none``  the frame as captured (progressive sources, or to look at the combing).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from urllib.parse import parse_qs

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.errors import DriverError
from edge.types import Frame

DEINTERLACE_MODES = ("none", "bob", "blend")
FIELD_ORDERS = ("tff", "bff")
#: Field spacing of 50 Hz interlaced video.
PAL_FIELD_NS = 20_000_000
RECONNECT_BACKOFF_S = (0.5, 1.0, 2.0, 5.0, 10.0)


def query(uri: str, query_string: str, known: set[str]) -> dict[str, str]:
    """The URI's options (last value wins); raises DriverError naming unknown ones."""
    q = {k: v[-1] for k, v in parse_qs(query_string, keep_blank_values=True).items()}
    unknown = sorted(set(q) - known)
    if unknown:
        raise DriverError(f"{uri!r}: unknown option(s) {', '.join(unknown)}; "
                          f"known: {', '.join(sorted(known))}")
    return q


def opt_float(uri: str, q: Mapping[str, str], key: str, default: float) -> float:
    if key not in q:
        return default
    try:
        return float(q[key])
    except ValueError:
        raise DriverError(f"{uri!r}: {key}={q[key]!r} is not a number") from None


def opt_choice(uri: str, q: Mapping[str, str], key: str, choices: tuple[str, ...],
               default: str) -> str:
    value = q.get(key, default).lower()
    if value not in choices:
        raise DriverError(f"{uri!r}: {key}={value!r}; accepted: {', '.join(choices)}")
    return value


def opt_bool(uri: str, q: Mapping[str, str], key: str, default: bool) -> bool:
    if key not in q:
        return default
    v = q[key].lower()
    if v in ("1", "true", "yes", "on"):
        return True
    if v in ("0", "false", "no", "off"):
        return False
    raise DriverError(f"{uri!r}: {key}={q[key]!r}; accepted: 0/1, true/false")


def to_bgr(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """HxW (grey) or HxWx4 (BGRA) -> HxWx3 BGR; HxWx3 unchanged."""
    if image.ndim == 2:
        return np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    if image.shape[2] == 4:
        return np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_BGRA2BGR))
    return image


def bob_fields(frame: NDArray[np.uint8], field_order: str = "tff") -> list[
        tuple[str, NDArray[np.uint8]]]:
    """The two fields of an interlaced frame, in exposure order, each line-doubled to the frame's
    height: [("top", img), ("bottom", img)] for ``tff``, reversed for ``bff``.

    The top field holds even lines (0, 2, ...), the bottom field odd lines; each is resized to
    full height with linear interpolation so that a field's lines land where they were on the
    sensor (the bottom field is shifted down by half a field line)."""
    if field_order not in FIELD_ORDERS:
        raise DriverError(f"field order {field_order!r}; accepted: {', '.join(FIELD_ORDERS)}")
    out = [("top", _line_double(frame[0::2], frame.shape[0], 0)),
           ("bottom", _line_double(frame[1::2], frame.shape[0], 1))]
    return out if field_order == "tff" else out[::-1]


def _line_double(field: NDArray[np.uint8], h: int, shift: int) -> NDArray[np.uint8]:
    """Full-height image whose row y samples field row (y - shift) / 2 by linear interpolation:
    the field's own lines are copied, the lines between are the mean of their neighbours
    (cv2.addWeighted; a general cv2.remap costs several times more)."""
    out = np.empty((h,) + field.shape[1:], dtype=np.uint8)
    n = field.shape[0]
    out[shift::2] = field[: len(range(shift, h, 2))]
    mids = range(1 - shift, h, 2)  # rows between two field lines (or beyond the last one)
    if shift == 0:
        m = min(len(mids), n - 1)  # row 2k+1 = mean(field k, field k+1)
        cv2.addWeighted(field[:m], 0.5, field[1:m + 1], 0.5, 0.0, dst=out[1:2 * m:2])
        out[2 * m + 1::2] = field[n - 1]
    else:
        out[0] = field[0]  # above the first bottom-field line: replicate
        m = min(len(mids) - 1, n - 1)  # row 2k = mean(field k-1, field k), k >= 1
        cv2.addWeighted(field[:m], 0.5, field[1:m + 1], 0.5, 0.0, dst=out[2:2 * m + 1:2])
        out[2 * m + 2::2] = field[n - 1]
    return out


def blend(frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Each line the mean of itself and the line below (rounded; the last line is kept)."""
    out = frame.copy()
    cv2.addWeighted(frame[:-1], 0.5, frame[1:], 0.5, 0.0, dst=out[:-1])
    return out


@dataclass(frozen=True, slots=True)
class StampResult:
    """What :class:`DropCounter` makes of one frame: its sequence number and how many frames
    the device timestamps say were skipped before it."""

    seq: int
    dropped: int


class DropCounter:
    """Dropped frames from gaps in device timestamps: a gap of k frame periods (rounded) means
    k - 1 frames never reached us. The period is nominal (from the configured fps); a gap below
    1.5 periods is jitter, not a drop."""

    def __init__(self, fps: float) -> None:
        if fps <= 0:
            raise DriverError(f"fps must be positive, got {fps:g}")
        self.period_ns = 1e9 / fps
        self.last_ns: int | None = None
        self.seq = -1
        self.dropped_total = 0

    def reset(self) -> None:
        self.last_ns = None

    def push(self, t_device_ns: int) -> StampResult:
        dropped = 0
        if self.last_ns is not None:
            gap = (t_device_ns - self.last_ns) / self.period_ns
            if gap >= 1.5:
                dropped = int(round(gap)) - 1
        self.last_ns = t_device_ns
        self.seq += 1 + dropped
        self.dropped_total += dropped
        return StampResult(self.seq, dropped)


def backoff_s(failures: int) -> float:
    return RECONNECT_BACKOFF_S[min(max(failures, 0), len(RECONNECT_BACKOFF_S) - 1)]


# --- JPEG pass-through with lazy decoding ------------------------------------------------------
class JpegError(DriverError):
    """Bytes that are not a complete baseline/progressive JPEG (no SOI, SOF or EOI marker)."""


#: Start-of-frame markers (ITU-T T.81 Table B.1): SOF0-3, 5-7, 9-11, 13-15 (not DHT C4, JPG C8,
#: DAC CC), each followed by length, precision, height, width.
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(height, width) in px from a JPEG's frame header, without decoding it.

    Walks the marker segments from SOI (T.81 B.1.1: 0xFF marker, 2-byte big-endian length that
    includes itself) to the first SOF. Raises :class:`JpegError` when the bytes do not start
    with SOI, a segment runs past the end, or scan data starts before any SOF."""
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise JpegError(f"not a JPEG: starts with {bytes(data[:2])!r}, not SOI (FF D8)")
    i = 2
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise JpegError(f"JPEG: no marker at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte (B.1.1.2)
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # TEM, RSTn: no length
            i += 2
            continue
        length = (data[i + 2] << 8) | data[i + 3]
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                break
            height = (data[i + 5] << 8) | data[i + 6]
            width = (data[i + 7] << 8) | data[i + 8]
            if height == 0 or width == 0:
                raise JpegError(f"JPEG: frame header says {width}x{height}")
            return height, width
        if marker == 0xDA:
            raise JpegError("JPEG: scan data before any frame header (SOF)")
        i += 2 + length
    raise JpegError(f"JPEG: truncated header ({n} bytes, no frame header)")


def check_jpeg(data: bytes) -> tuple[int, int]:
    """(height, width) of a JPEG that looks complete: SOI, a frame header and EOI (FF D9) at the
    end (a capture cut short, the usual corrupt MJPEG buffer, has no EOI). Cheap: no decoding,
    so damage inside the entropy-coded data only shows when the pixels are decoded. Some
    cameras pad buffers after EOI with zeros; those are allowed. Raises :class:`JpegError`."""
    hw = jpeg_size(data)
    end = len(data)
    while end > 2 and data[end - 1] == 0:
        end -= 1
    if end < 4 or data[end - 2] != 0xFF or data[end - 1] != 0xD9:
        raise JpegError(f"JPEG of {len(data)} bytes has no end-of-image marker (truncated)")
    return hw


def decode_jpeg(data: bytes) -> NDArray[np.uint8]:
    """HxWx3 BGR pixels of a JPEG (OpenCV / libjpeg). Raises :class:`JpegError`."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise JpegError(f"JPEG of {len(data)} bytes does not decode")
    return np.asarray(image, dtype=np.uint8)


_IMAGE_SLOT = Frame.__dict__["image"]  # the slot Frame's image lives in


class JpegFrame(Frame):
    """A :class:`~edge.types.Frame` from a camera that delivers JPEG (MJPEG over V4L2, MJPEG
    files, IP cameras' snapshots), whose ``image`` is decoded from ``jpeg`` only when first
    read, then kept.

    What a real MJPEG camera costs the host: recording stores ``jpeg`` as it arrived (no encode,
    and with lazy decoding no decode either), so only the consumers that need pixels (the
    fusion, for the frames it takes) pay for decoding. ``image`` is exactly
    ``decode_jpeg(jpeg)``. Still frozen; construct with :meth:`from_jpeg`. ``height_width``
    comes from the JPEG header, so sizes are known without decoding. Reading ``image`` of bytes
    that do not decode raises :class:`JpegError` (the reader checks each buffer's markers with
    :func:`check_jpeg`, which catches truncated captures, not damage inside the data).
    A thread reading ``image`` while another decodes it waits for that decode.
    """

    __slots__ = ("_hw", "_lock")
    _hw: tuple[int, int]
    _lock: threading.Lock

    @classmethod
    def from_jpeg(cls, camera: str, seq: int, t_sample_ns: int, t_recv_ns: int,
                  t_device_ns: int, jpeg: bytes, height_width: tuple[int, int] | None = None
                  ) -> JpegFrame:
        """A lazily decoded frame of ``jpeg``; ``height_width`` from :func:`check_jpeg` (read
        from the header when not given). Raises :class:`JpegError` on a header that does not
        parse."""
        hw = height_width if height_width is not None else jpeg_size(jpeg)
        f = cls(camera, seq, t_sample_ns, t_recv_ns, t_device_ns, None,  # type: ignore[arg-type]
                jpeg=bytes(jpeg))
        object.__setattr__(f, "_hw", (int(hw[0]), int(hw[1])))
        object.__setattr__(f, "_lock", threading.Lock())
        return f

    @property  # type: ignore[override]
    def image(self) -> NDArray[np.uint8]:
        img = _IMAGE_SLOT.__get__(self, Frame)
        if img is None:
            lock = getattr(self, "_lock", None)  # (none after pickling or replace())
            with lock if lock is not None else contextlib.nullcontext():
                # a second thread arriving during the decode waits for it instead of
                # decoding again (the service may start decoding ahead of the fusion)
                img = _IMAGE_SLOT.__get__(self, Frame)
                if img is None:
                    assert self.jpeg is not None
                    img = decode_jpeg(self.jpeg)
                    _IMAGE_SLOT.__set__(self, img)
        return img  # type: ignore[no-any-return]

    @image.setter
    def image(self, value: NDArray[np.uint8] | None) -> None:
        # only the dataclass __init__ gets here (object.__setattr__); Frame stays frozen
        _IMAGE_SLOT.__set__(self, value)

    @property
    def decoded(self) -> bool:
        """Whether ``image`` has been decoded already."""
        return _IMAGE_SLOT.__get__(self, Frame) is not None

    @property
    def height_width(self) -> tuple[int, int]:
        """(height, width) px, from the JPEG header (no decoding)."""
        try:
            return self._hw
        except AttributeError:  # made by dataclasses.replace: not through from_jpeg
            img = _IMAGE_SLOT.__get__(self, Frame)
            hw = img.shape[:2] if img is not None else jpeg_size(self.jpeg or b"")
            object.__setattr__(self, "_hw", (int(hw[0]), int(hw[1])))
            return self._hw
