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

from collections.abc import Mapping
from dataclasses import dataclass
from urllib.parse import parse_qs

import cv2
import numpy as np
from numpy.typing import NDArray

from drivers.errors import DriverError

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
