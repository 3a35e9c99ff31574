"""A timeline picture of a log (``kinefuse log info LOG --plot timeline.png``).

One strip per topic with an expected rate: the measured rate in 1 s bins as bars, green within 10%
of the expected rate, orange below it, red where nothing came; dropouts and recorder
errors/warnings as ticks on their own strips; segment boundaries as vertical lines. Drawn with
OpenCV only (no matplotlib on the board).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray


@dataclass
class TimelineData:
    """Per-topic message times (UTC ns) plus event markers, gathered from a log."""

    t0: int
    t1: int
    times: dict[str, list[int]] = field(default_factory=dict)
    expected_hz: dict[str, float] = field(default_factory=dict)
    dropouts: list[tuple[int, str]] = field(default_factory=list)  # (t, text)
    problems: list[tuple[int, str, str]] = field(default_factory=list)  # (t, level, text)
    boundaries: list[int] = field(default_factory=list)


def rate_bins(times: Sequence[int], t0: int, t1: int, bin_s: float = 1.0) -> NDArray[np.float64]:
    """Messages per second in consecutive bins of ``bin_s`` from ``t0`` to ``t1`` (ns); the
    last, partial bin is divided by the time it covers."""
    dur_s = (t1 - t0) / 1e9
    n_bins = int(np.ceil(dur_s / bin_s)) if dur_s > 0 else 0
    if n_bins <= 0:
        return np.zeros(0)
    idx = ((np.asarray(times, dtype=np.int64) - t0) // int(bin_s * 1e9)).astype(np.int64)
    idx = np.clip(idx[idx >= 0], 0, n_bins - 1)
    width = np.full(n_bins, bin_s)
    width[-1] = max(dur_s - (n_bins - 1) * bin_s, 1e-3)
    out: NDArray[np.float64] = np.bincount(idx, minlength=n_bins).astype(np.float64) / width
    return out


def gather(files: Iterable[Path]) -> TimelineData:
    """Read message times (no decoding, except dropouts and diagnostics) from segment files."""
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from mcap.reader import make_reader

    from edge import topics as T
    from edge.recorder import schemas as S

    data: TimelineData | None = None
    for f in files:
        with open(f, "rb") as fh:
            r = make_reader(fh)
            for _s, ch, m in r.iter_messages(log_time_order=False):
                if data is None:
                    data = TimelineData(m.log_time, m.log_time)
                data.t0 = min(data.t0, m.log_time)
                data.t1 = max(data.t1, m.log_time)
                if ch.topic == "/dropouts":
                    d = S.DropoutMsg.FromString(m.data)
                    data.dropouts.append((m.log_time, f"{d.topic} {d.count} ({d.reason})"))
                elif ch.topic == "/diagnostics":
                    lg = Log.FromString(m.data)
                    if lg.level >= Log.WARNING:
                        data.problems.append((m.log_time, Log.Level.Name(lg.level).lower(),
                                              lg.message))
                try:
                    spec = T.lookup(ch.topic)
                except KeyError:
                    continue
                if spec.rate_hz > 0:
                    data.times.setdefault(ch.topic, []).append(m.log_time)
                    data.expected_hz[ch.topic] = spec.rate_hz
        if data is not None:
            data.boundaries.append(data.t1)
    if data is None:
        data = TimelineData(0, 0)
    if data.boundaries:
        data.boundaries.pop()  # the end of the last segment is the end of the picture
    return data


def render(data: TimelineData, width: int = 1400, strip_h: int = 46) -> NDArray[np.uint8]:
    """BGR image of the timeline."""
    import cv2

    topics = sorted(data.times)
    rows = len(topics) + 2
    left, top, right = 230, 40, 20
    h = top + rows * strip_h + 40
    img = np.full((h, width, 3), 255, np.uint8)
    dur_s = max((data.t1 - data.t0) / 1e9, 1.0)
    plot_w = width - left - right

    def x_of(t_ns: int) -> int:
        return left + int((t_ns - data.t0) / 1e9 / dur_s * plot_w)

    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, f"log timeline: {dur_s:.1f} s, 1 s bins (green: rate within 10% of the "
                "table, orange: low, red: none; purple lines: segment boundaries)", (10, 25),
                font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for i, topic in enumerate(topics):
        y0 = top + i * strip_h
        exp = data.expected_hz[topic]
        rates = rate_bins(data.times[topic], data.t0, data.t1)
        cv2.putText(img, f"{topic} ({exp:g} Hz)", (8, y0 + strip_h // 2 + 5), font, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
        cv2.rectangle(img, (left, y0 + 4), (left + plot_w, y0 + strip_h - 4), (235, 235, 235), -1)
        for b, r in enumerate(rates):
            xa = left + int(b / dur_s * plot_w)
            xb = max(xa + 1, left + int(min(b + 1, dur_s) / dur_s * plot_w) - 1)
            frac = min(r / exp, 1.2) if exp else 0.0
            bar = int(frac / 1.2 * (strip_h - 10))
            if r == 0:
                color = (40, 40, 220)
                cv2.rectangle(img, (xa, y0 + 6), (xb, y0 + strip_h - 6), color, -1)
                continue
            color = (60, 170, 60) if r >= 0.9 * exp else (30, 140, 240)
            cv2.rectangle(img, (xa, y0 + strip_h - 5 - bar), (xb, y0 + strip_h - 5), color, -1)
        y_exp = y0 + strip_h - 5 - int(1 / 1.2 * (strip_h - 10))
        cv2.line(img, (left, y_exp), (left + plot_w, y_exp), (90, 90, 90), 1)
    for j, (label, marks, color) in enumerate((
            ("dropouts", [(t, s) for t, s in data.dropouts], (40, 40, 220)),
            ("warnings/errors", [(t, s) for t, _, s in data.problems], (30, 140, 240)))):
        y0 = top + (len(topics) + j) * strip_h
        cv2.putText(img, f"{label} ({len(marks)})", (8, y0 + strip_h // 2 + 5), font, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
        cv2.rectangle(img, (left, y0 + 4), (left + plot_w, y0 + strip_h - 4), (245, 245, 245), -1)
        for t, _s in marks:
            x = x_of(t)
            cv2.line(img, (x, y0 + 6), (x, y0 + strip_h - 6), color, 2)
    for t in data.boundaries:
        x = x_of(t)
        cv2.line(img, (x, top), (x, top + rows * strip_h), (160, 60, 160), 1)
    y_axis = top + rows * strip_h + 20
    step = max(1, int(np.ceil(dur_s / 10)))
    for s in range(0, int(dur_s) + 1, step):
        x = left + int(s / dur_s * plot_w)
        cv2.line(img, (x, y_axis - 15), (x, y_axis - 10), (0, 0, 0), 1)
        cv2.putText(img, f"{s}s", (x - 8, y_axis + 5), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def write_timeline(files: Iterable[Path], out: Path) -> TimelineData:
    """Gather and render to ``out`` (PNG). Raises OSError when it cannot be written."""
    import cv2

    data = gather(files)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), render(data)):
        raise OSError(f"cannot write {out}")
    return data
