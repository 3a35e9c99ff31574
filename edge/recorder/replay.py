"""Replay backends: ``imu+replay://LOG[#node]`` and ``cam+replay://LOG[#camera]``.

They read a recorded log (one ``.mcap`` file or a directory of segments) and yield exactly the
:class:`edge.types.ImuSample` / :class:`edge.types.Frame` values the live drivers yielded (same
host times, sequence numbers, raw counts and SI values; camera pixels are the decoded JPEG), so the
fusion loop runs unchanged on recorded sessions.

URI: ``imu+replay:///abs/path/session_dir#left_forearm`` or ``imu+replay://relative/log.mcap``;
query ``?realtime=1`` paces delivery by the recorded receive times (``&speed=2`` twice as fast);
without it, samples come as fast as the reader can go. ``?batch=N`` (IMU) caps the samples one
``read()`` returns (default 64).

At the end of the log ``read()`` returns ``[]`` / ``None``, :attr:`eof` becomes True and one
``DISCONNECTED`` event ("end of log") is emitted.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from drivers.base import CameraDriver, ImuDriver
from drivers.errors import DeviceNotFound, DriverError
from edge.recorder import encode as E
from edge.recorder.errors import LogFormatError
from edge.recorder.reading import LogMessage, iter_messages, log_files
from edge.topics import IMU_PREFIX
from edge.types import DriverEvent, EventKind, Frame, ImuSample


class _ReplayUri:
    def __init__(self, uri: str, scheme: str) -> None:
        parts = urlsplit(uri)
        if parts.scheme.lower() != scheme:
            raise DriverError(f"{uri!r}: expected a {scheme}:// URI")
        raw = parts.netloc + parts.path
        if not raw:
            raise DriverError(f"{uri!r}: no log path (e.g. {scheme}:///var/lib/kinefuse/logs/x)")
        self.path = Path(raw)
        self.select = parts.fragment or None
        q = {k: v[-1] for k, v in parse_qs(parts.query).items()}
        known = {"realtime", "speed", "batch"}
        unknown = set(q) - known
        if unknown:
            raise DriverError(f"{uri!r}: unknown query keys {sorted(unknown)}; "
                              f"accepted: {', '.join(sorted(known))}")
        self.realtime = q.get("realtime", "0").lower() in ("1", "true", "yes")
        try:
            self.speed = float(q.get("speed", "1"))
            self.batch = int(q.get("batch", "64"))
        except ValueError as exc:
            raise DriverError(f"{uri!r}: speed must be a number, batch an integer") from exc
        if not self.speed > 0 or self.batch < 1:
            raise DriverError(f"{uri!r}: speed must be > 0 and batch >= 1")


class _Pacer:
    """Maps recorded receive times to wall time for ?realtime=1 (monotonic clock).

    All open replay drivers of one log share one origin (the first message any of them paced and
    the wall time it was delivered), so an IMU replay and a camera replay of the same session stay
    aligned as they were recorded; a driver whose stream starts earlier catches up at once. The
    origin lives as long as one of those drivers is open.
    """

    _shared: dict[tuple[str, float], list[Any]] = {}  # key -> [origin or None, users]
    _lock = threading.Lock()

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self.origin: tuple[int, int] | None = None  # (log time, wall time)
        self.key: tuple[str, float] | None = None

    def bind(self, path: Path) -> None:
        """Share the origin with the other open drivers replaying ``path`` at the same speed."""
        self.key = (str(path.resolve()), self.speed)
        with _Pacer._lock:
            _Pacer._shared.setdefault(self.key, [None, 0])[1] += 1

    def release(self) -> None:
        if self.key is None:
            return
        with _Pacer._lock:
            entry = _Pacer._shared.get(self.key)
            if entry is not None:
                entry[1] -= 1
                if entry[1] <= 0:
                    del _Pacer._shared[self.key]
        self.key = None

    def wait_s(self, log_time: int) -> float:
        """Seconds until ``log_time`` is due (<= 0: due now)."""
        now = time.monotonic_ns()
        if self.origin is None:
            if self.key is None:
                self.origin = (log_time, now)
            else:
                with _Pacer._lock:
                    entry = _Pacer._shared.setdefault(self.key, [None, 1])
                    if entry[0] is None:
                        entry[0] = (log_time, now)
                    self.origin = entry[0]
        assert self.origin is not None
        due = self.origin[1] + (log_time - self.origin[0]) / self.speed
        return (due - now) / 1e9


def _imu_nodes(files: list[Path]) -> set[str]:
    """Nodes with an IMU channel in any of ``files`` (from the summaries; cheap)."""
    from mcap.reader import make_reader

    nodes: set[str] = set()
    for f in files:
        try:
            with open(f, "rb") as fh:
                summary = make_reader(fh).get_summary()
        except Exception as exc:  # any unreadable file is a missing device here
            raise DeviceNotFound(f"{f}: cannot read MCAP summary: {exc}") from exc
        if summary is not None:
            nodes |= {c.topic[len(IMU_PREFIX):] for c in summary.channels.values()
                      if c.topic.startswith(IMU_PREFIX)}
    return nodes


class ReplayImuDriver(ImuDriver):
    """IMU samples from a log; ``#node`` selects one node (default: every node)."""

    schemes = ("imu+replay",)

    def __init__(self, uri: str) -> None:
        super().__init__(uri)
        self._u = _ReplayUri(uri, "imu+replay")
        self._it: Iterator[LogMessage] | None = None
        self._next: LogMessage | None = None
        self._pacer = _Pacer(self._u.speed)
        self.eof = False
        self._files: list[Path] = []

    @property
    def info(self) -> str:
        which = f"node {self._u.select}" if self._u.select else "all nodes"
        mode = f"real time x{self._u.speed:g}" if self._u.realtime else "as fast as possible"
        return f"replay of {self._u.path} ({which}, {mode})"

    def _open(self) -> None:
        try:
            self._files = log_files(self._u.path)
        except LogFormatError as exc:
            raise DeviceNotFound(f"{self.uri}: {exc}") from exc
        if self._u.select:
            nodes = _imu_nodes(self._files)
            if self._u.select not in nodes:
                raise DeviceNotFound(f"{self.uri}: no node {self._u.select!r} in the log; it has "
                                     f"{', '.join(sorted(nodes)) or 'no IMU topics'}")
            self._it = iter_messages(self._files, topics=[IMU_PREFIX + self._u.select])
        else:
            self._it = iter_messages(self._files, topic_prefix=IMU_PREFIX)
        if self._u.realtime:
            self._pacer.bind(self._u.path)
        self._emit(DriverEvent(self._u.select or "replay", EventKind.CONNECTED, time.monotonic_ns(),
                               f"replaying {len(self._files)} segment(s) from {self._u.path}"))

    def _pull(self) -> LogMessage | None:
        if self._next is not None:
            m, self._next = self._next, None
            return m
        assert self._it is not None
        try:
            return next(self._it)
        except StopIteration:
            return None
        except LogFormatError as exc:
            raise DriverError(f"{self.uri}: {exc}") from exc

    def _end(self) -> None:
        if not self.eof:
            self.eof = True
            self._emit(DriverEvent(self._u.select or "replay", EventKind.DISCONNECTED,
                                   time.monotonic_ns(), "end of log"))

    def _read(self, timeout: float) -> list[ImuSample]:
        out: list[ImuSample] = []
        if self.eof:
            if timeout > 0:
                time.sleep(min(timeout, 0.01))
            return out
        deadline = time.monotonic() + max(timeout, 0.0)
        while len(out) < self._u.batch:
            m = self._pull()
            if m is None:
                self._end()
                break
            if self._u.realtime:
                wait = self._pacer.wait_s(m.log_time)
                if wait > 0:
                    if out:
                        self._next = m
                        break
                    left = deadline - time.monotonic()
                    if wait > left:
                        self._next = m
                        if left > 0:
                            time.sleep(left)
                        break
                    time.sleep(wait)
            out.append(E.decode_imu(m.data))
        return out

    def _close(self) -> None:
        self._it = None
        self._pacer.release()


class ReplayCamera(CameraDriver):
    """Camera frames from a log; ``#camera`` selects a camera name (default: any)."""

    schemes = ("cam+replay",)

    def __init__(self, uri: str) -> None:
        super().__init__(uri)
        self._u = _ReplayUri(uri, "cam+replay")
        self._it: Iterator[LogMessage] | None = None
        self._pending: dict[int, dict[str, LogMessage]] = {}
        self._ready: Frame | None = None
        self._ready_log_time = 0
        self._pacer = _Pacer(self._u.speed)
        self.eof = False

    @property
    def info(self) -> str:
        mode = f"real time x{self._u.speed:g}" if self._u.realtime else "as fast as possible"
        return f"camera replay of {self._u.path} ({mode})"

    def _open(self) -> None:
        try:
            files = log_files(self._u.path)
        except LogFormatError as exc:
            raise DeviceNotFound(f"{self.uri}: {exc}") from exc
        self._it = iter_messages(files, topics=["/camera/image", "/camera/image_raw",
                                                "/camera/frame_info"])
        if self._u.realtime:
            self._pacer.bind(self._u.path)
        self._emit(DriverEvent(self._u.select or "replay", EventKind.CONNECTED, time.monotonic_ns(),
                               f"replaying video from {self._u.path}"))

    def _next_frame(self) -> tuple[Frame, int] | None:
        assert self._it is not None
        while True:
            try:
                m = next(self._it)
            except StopIteration:
                return None
            except LogFormatError as exc:
                raise DriverError(f"{self.uri}: {exc}") from exc
            slot = self._pending.setdefault(m.sequence, {})
            slot["info" if m.topic == "/camera/frame_info" else "image"] = m
            if len(slot) == 2:
                del self._pending[m.sequence]
                # a stale half pair (its partner lost) would otherwise accumulate forever
                for k in [k for k in self._pending if k < m.sequence - 50]:
                    del self._pending[k]
                try:
                    fr = E.decode_frame(slot["info"].data, slot["image"].schema,
                                        slot["image"].data)
                except ValueError as exc:
                    self._emit(DriverEvent("replay", EventKind.ERROR, time.monotonic_ns(),
                                           str(exc)))
                    continue
                if self._u.select and fr.camera != self._u.select:
                    continue
                return fr, slot["image"].log_time

    def _read(self, timeout: float) -> Frame | None:
        if self.eof:
            if timeout > 0:
                time.sleep(min(timeout, 0.01))
            return None
        if self._ready is None:
            nxt = self._next_frame()
            if nxt is None:
                self.eof = True
                self._emit(DriverEvent(self._u.select or "replay", EventKind.DISCONNECTED,
                                       time.monotonic_ns(), "end of log"))
                return None
            self._ready, self._ready_log_time = nxt
        if self._u.realtime:
            wait = self._pacer.wait_s(self._ready_log_time)
            if wait > timeout:
                if timeout > 0:
                    time.sleep(timeout)
                return None
            if wait > 0:
                time.sleep(wait)
        fr, self._ready = self._ready, None
        return fr

    def _close(self) -> None:
        self._it = None
        self._pacer.release()
