"""The time-synchronising MCAP recorder: a writer thread that never blocks the device readers.

Producers (driver reader threads, the fusion loop) call the ``write_*`` methods, which only append
to a bounded in-memory queue (about a microsecond; no lock on the hot path, no I/O, no encoding).
One writer thread encodes protobuf messages, writes LZ4 chunks of about 1 MiB through the ``mcap``
package, flushes and fsyncs about once a second (so a power cut costs at most about a second),
rotates segments by size and by duration, enforces retention (free-space floor, total size cap) and
degrades gracefully when the disk is full: video stops first, then everything but IMU, then IMU,
each step with a diagnostic; it comes back when space does.

Nothing is lost silently: when the queue overflows, or a message cannot be written, it is counted
per topic and reason and written as a ``/dropouts`` record (and reported by :meth:`status`).

Time (DESIGN.md): ``log_time`` = receive time, ``publish_time`` = sample time, both host-monotonic
nanoseconds mapped to UTC by ONE anchor (``utc_offset_ns = utc_anchor_ns - mono_anchor_ns``) taken
in :meth:`Recorder.start` and stored in every segment's ``kinefuse.session`` metadata.

Typical use::

    rec = Recorder(RecorderConfig(directory=Path("/var/lib/kinefuse/logs")), SessionMetadata(...))
    rec.start()                 # salvages .active files left by a power cut, opens a segment
    rec.write_imu(sample)       # from any thread; returns False when it had to drop
    rec.write_frame(frame)      # JPEG-encoded on the writer thread unless jpeg_bytes is given
    status = rec.stop()         # drains the queue, finishes the segment (renamed to .mcap)
"""

from __future__ import annotations

import errno
import json
import platform
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, is_dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from edge import __version__
from edge import topics as T
from edge.clock import SyncExchange
from edge.recorder import encode as E
from edge.recorder.errors import RecorderError, SalvageError
from edge.recorder.salvage import ACTIVE_SUFFIX, SalvageResult, salvage
from edge.recorder.segment import COMPRESSION, FileSystem, SegmentWriter
from edge.types import DriverEvent, Frame, ImuSample

RESERVE_NAME = ".kinefuse-reserve"

# Queue item kinds (small ints: the hot path stores (kind, payload) tuples only).
_IMU, _FRAME, _POSE, _J2D, _EVENT, _LOG, _CLOCK, _DROP, _LATCH, _SYNC, _IMUS = range(11)

#: Degradation levels on a full disk and the topic kinds each level still writes.
LEVEL_NAMES: tuple[str, ...] = ("all", "no_video", "imu_only", "stopped")
_LEVEL_ALLOWS: tuple[frozenset[str] | None, ...] = (
    None,  # everything
    frozenset({"imu", "static", "pose", "joints2d", "clock", "dropout", "event", "diagnostic",
               "log"}),
    frozenset({"imu", "dropout", "diagnostic"}),
    frozenset(),
)
_LEVEL_MESSAGES: tuple[str, ...] = (
    "disk: space is back; recording everything again",
    "disk: VIDEO RECORDING STOPPED (IMU, pose and events still recorded)",
    "disk: only IMU samples are recorded now (pose, 2D joints, events stopped)",
    "disk: IMU RECORDING STOPPED; nothing is recorded until space is freed",
)


@dataclass(frozen=True, slots=True)
class RecorderConfig:
    """Recorder parameters (sizes in bytes, durations in seconds). Raises RecorderError."""

    directory: Path
    name: str = "kinefuse"
    chunk_size_bytes: int = 1 << 20
    compression: str = "lz4"
    flush_interval_s: float = 1.0
    segment_max_bytes: int = 1 << 30
    segment_max_s: float = 900.0
    free_space_floor_bytes: int = 512 << 20
    total_size_cap_bytes: int = 0  # 0: no cap
    queue_max_items: int = 50_000
    queue_max_bytes: int = 128 << 20  # frame payloads held in the queue
    video_format: str = "jpeg"
    jpeg_quality: int = 90
    #: frame_id of images and of the default camera calibration; /tf_static should place it
    #: (world -> camera) so Foxglove's 3D and image panels line up. The camera's own name is
    #: kept in /camera/frame_info.
    camera_frame_id: str = "camera"
    salvage_on_start: bool = True
    #: bytes kept allocated in the directory and released on a full disk, so the segment that
    #: hit ENOSPC can still get its summary (salvage) instead of staying .active
    reserve_bytes: int = 1 << 20
    retention_interval_s: float = 2.0
    silence_s: float = 2.0
    resume_after_s: float = 10.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "directory", Path(self.directory))
        if self.compression not in COMPRESSION:
            raise RecorderError(f"recorder.compression = {self.compression!r}; accepted: "
                                f"{', '.join(COMPRESSION)}")
        if self.video_format not in ("jpeg", "raw"):
            raise RecorderError(f"recorder.video_format = {self.video_format!r}; "
                                "accepted: jpeg, raw")
        if not self.name or "/" in self.name:
            raise RecorderError(f"recorder.name = {self.name!r}: must be a non-empty file name")
        for key in ("chunk_size_bytes", "segment_max_bytes", "queue_max_items", "queue_max_bytes"):
            if getattr(self, key) <= 0:
                raise RecorderError(f"recorder.{key} = {getattr(self, key)!r}: must be > 0")
        for key in ("flush_interval_s", "segment_max_s", "retention_interval_s", "silence_s"):
            if not getattr(self, key) > 0:
                raise RecorderError(f"recorder.{key} = {getattr(self, key)!r}: must be > 0")
        if self.free_space_floor_bytes < 0 or self.total_size_cap_bytes < 0:
            raise RecorderError("recorder.free_space_floor_bytes and total_size_cap_bytes "
                                "must be >= 0 (0 disables)")
        if not 1 <= self.jpeg_quality <= 100:
            raise RecorderError(f"recorder.jpeg_quality = {self.jpeg_quality}: accepted 1..100")

    @property
    def effective_segment_max_bytes(self) -> int:
        """A size cap only works as a ring buffer if segments are a fraction of it."""
        if self.total_size_cap_bytes:
            return max(1 << 16, min(self.segment_max_bytes, self.total_size_cap_bytes // 4))
        return self.segment_max_bytes


@dataclass(frozen=True)
class SessionMetadata:
    """What every segment carries as MCAP metadata records and attachments.

    ``subject`` is an :class:`edge.types.SubjectMeasurements` or a mapping; ``rig`` and
    ``calibration`` are free-form mappings (nested values are stored as JSON); ``firmware`` maps
    node -> firmware version; ``camera_calibration`` (``K``, ``width``, ``height``, ``D``...)
    becomes a latched ``/camera/calibration``; ``static_transforms`` (``child: (parent, xyz,
    wxyz)``) a latched ``/tf_static``; ``config_text`` is attached as ``config_name``.
    """

    device_name: str = field(default_factory=socket.gethostname)
    rig: Mapping[str, Any] = field(default_factory=dict)
    subject: Any = None
    calibration: Mapping[str, Any] = field(default_factory=dict)
    firmware: Mapping[str, str] = field(default_factory=dict)
    software: Mapping[str, str] = field(default_factory=dict)
    config_text: str | None = None
    config_name: str = "kinefuse.toml"
    camera_calibration: Mapping[str, Any] | None = None
    static_transforms: Mapping[str, tuple[str, Sequence[float], Sequence[float]]] = field(
        default_factory=dict)


@dataclass(frozen=True, slots=True)
class Diagnostic:
    """Something the recorder wants the service (and the log's /diagnostics) to know."""

    t_ns: int
    level: str  # info | warning | error
    code: str
    message: str


@dataclass(frozen=True)
class RecorderStatus:
    """A snapshot of the recorder (counts since start)."""

    running: bool
    level: str
    segment: Path | None
    finished_segments: tuple[Path, ...]
    written: dict[str, int]
    dropped: dict[str, dict[str, int]]  # topic -> reason -> count
    queue_depth: int
    utc_offset_ns: int

    @property
    def dropped_total(self) -> int:
        return sum(sum(r.values()) for r in self.dropped.values())


def _flat(value: Any) -> str:
    if isinstance(value, str):
        return value
    if is_dataclass(value) and not isinstance(value, type):
        value = asdict(value)
    return json.dumps(value, default=str, sort_keys=True)


def _flat_map(m: Mapping[str, Any]) -> dict[str, str]:
    return {str(k): _flat(v) for k, v in m.items()}


class Recorder:
    """The recorder (see the module docstring). Every public method is thread-safe."""

    def __init__(self, config: RecorderConfig, metadata: SessionMetadata | None = None, *,
                 fs: FileSystem | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 utc_ns: Callable[[], int] = time.time_ns) -> None:
        self.config = config
        self.metadata = metadata or SessionMetadata()
        self._fs = fs or FileSystem()
        self._clock = clock_ns
        self._utc = utc_ns
        self._q: deque[tuple[int, Any]] = deque()
        self._qmax = config.queue_max_items
        self._qbytes = 0
        self._qbytes_lock = threading.Lock()
        self._accepting = False
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._state_lock = threading.Lock()
        # anchor: one per session (start())
        self.mono_anchor_ns = 0
        self.utc_anchor_ns = 0
        self.utc_offset_ns = 0
        self.session_id = ""
        # writer-thread state
        self._seg: SegmentWriter | None = None
        self._seg_index = 0
        self._finished: list[tuple[Path, int]] = []
        self._level = 0
        self._level_changed_ns = 0
        self._reopen_after_ns = 0
        self._latched: dict[str, Any] = {}
        self._imu_msgs: dict[str, Any] = {}  # node -> its kinefuse.ImuSample, reused
        self._imu_topics: dict[str, str] = {}  # node -> /imu/<node> (write_imus batches)
        self._written: dict[str, int] = {}
        self._last_seen: dict[str, int] = {}
        self._silent: set[str] = set()
        # topics whose sources were ended on purpose (sources_ended) or that are written at an
        # offline computation's pace (offline_topics): never "silent"
        self._ended_lock = threading.Lock()
        self._ended_pending: list[tuple[str, tuple[str, ...], str, int]] = []
        self._ended: set[str] = set()
        # drops: (topic, reason) -> [count, t_first, t_last, source]; producers and writer
        self._drops_lock = threading.Lock()
        self._drops_pending: dict[tuple[str, str], list[Any]] = {}
        self._drops_total: dict[str, dict[str, int]] = {}
        self._last_overflow_diag_ns = -(1 << 62)
        self._diag_out: deque[Diagnostic] = deque(maxlen=1000)
        self._diag_pending: deque[Diagnostic] = deque(maxlen=1000)
        self._lock_fh: Any = None

    # ---------------------------------------------------------------- life cycle
    def start(self) -> None:
        """Take the UTC anchor, salvage ``.active`` leftovers, open a segment, start the thread.

        Raises RecorderError when the directory cannot be created or the first segment cannot
        be opened.
        """
        if self._thread is not None:
            raise RecorderError("recorder already started")
        cfg = self.config
        try:
            cfg.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecorderError(f"cannot create log directory {cfg.directory}: {exc}") from exc
        # One anchor for the whole session: monotonic and UTC read back to back.
        self.mono_anchor_ns = self._clock()
        self.utc_anchor_ns = self._utc()
        self.utc_offset_ns = self.utc_anchor_ns - self.mono_anchor_ns
        stamp = datetime.fromtimestamp(self.utc_anchor_ns / 1e9, UTC).strftime("%Y%m%dT%H%M%SZ")
        self.session_id = f"{cfg.name}_{stamp}"
        self._lock_directory()
        if cfg.salvage_on_start:
            self._salvage_leftovers()
        self._make_reserve()
        self._scan_finished()
        now = self._clock()
        try:
            self._open_segment(now)
        except OSError as exc:
            self._unlock()
            raise RecorderError(f"cannot open a log segment in {cfg.directory}: {exc}") from exc
        self._accepting = True
        self._thread = threading.Thread(target=self._run, name="kinefuse-recorder", daemon=True)
        self._thread.start()

    def _lock_directory(self) -> None:
        """One recorder per directory: start-up salvage must never touch a live segment."""
        import fcntl

        path = self.config.directory / ".kinefuse-recorder.lock"
        fh = open(path, "a")  # noqa: SIM115 (held until the writer thread ends)
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            fh.close()
            raise RecorderError(f"another recorder is writing to {self.config.directory} "
                                f"(lock {path} is held)") from exc
        self._lock_fh = fh

    def _unlock(self) -> None:
        fh, self._lock_fh = self._lock_fh, None
        if fh is not None:
            fh.close()  # closing releases the flock

    def stop(self, timeout: float = 30.0) -> RecorderStatus:
        """Stop accepting, drain the queue, finish the segment. Idempotent.

        Raises RecorderError when the writer thread does not finish within ``timeout``.
        """
        self._accepting = False
        if self._thread is not None:
            self._stopping = True
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RecorderError(f"recorder writer did not finish within {timeout} s")
            # a producer that passed the _accepting check just as we stopped: count, don't lose
            while self._q:
                kind, payload = self._q.popleft()
                self._drop_now(kind, payload, "recorder_stopped")
        return self.status()

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---------------------------------------------------------------- producer API
    def _put(self, kind: int, payload: Any, nbytes: int = 0) -> bool:
        if not self._accepting:
            self._drop_now(kind, payload, "recorder_stopped")
            return False
        if len(self._q) >= self._qmax:
            self._drop_now(kind, payload, "queue_full")
            return False
        if nbytes:
            with self._qbytes_lock:
                if self._qbytes + nbytes > self.config.queue_max_bytes:
                    full = True
                else:
                    self._qbytes += nbytes
                    full = False
            if full:
                self._drop_now(kind, payload, "queue_full")
                return False
        self._q.append((kind, payload))
        return True

    def write_imu(self, sample: ImuSample) -> bool:
        """Queue one IMU sample for ``/imu/<node>``; False when it was dropped (and counted)."""
        return self._put(_IMU, sample)

    def write_imus(self, samples: Iterable[ImuSample]) -> int:
        """Queue IMU samples (any nodes, each node's in order) as one queue entry, written in
        one pass by the writer thread (the same records as :meth:`write_imu` for each, a
        few us a sample cheaper: one hand-over, per-node lookups once); returns how many
        were accepted: all, or none when the queue is full or the recorder stopped (then
        each is counted as dropped)."""
        batch = list(samples)  # the caller may reuse its list
        if not batch:
            return 0
        return len(batch) if self._put(_IMUS, batch) else 0

    def write_frame(self, frame: Frame, jpeg_bytes: bytes | None = None) -> bool:
        """Queue a camera frame. Without ``jpeg_bytes`` (and video_format 'jpeg') the writer
        thread encodes it (OpenCV, ``jpeg_quality``); pass the bytes when the capture device
        already delivers JPEG (MJPEG dongles, IP cameras) to avoid the cost. ``frame.jpeg``
        (the camera's own bytes, see :class:`edge.types.Frame`) is used when ``jpeg_bytes`` is
        not given, so a pass-through camera is never re-encoded."""
        if jpeg_bytes is None:
            jpeg_bytes = frame.jpeg
        nbytes = len(jpeg_bytes) if jpeg_bytes is not None else int(frame.image.nbytes)
        return self._put(_FRAME, (frame, jpeg_bytes), nbytes)

    def write_pose(self, t_ns: int, segments: Mapping[str, Sequence[float]],
                   joints3d: Mapping[str, Sequence[float]],
                   gates: Mapping[str, Mapping[str, Any]] | None = None,
                   joints2d: Mapping[str, Sequence[float]] | None = None,
                   confidence: Mapping[str, float] | None = None,
                   predicted: Mapping[str, Sequence[float]] | None = None,
                   camera: str = "camera") -> bool:
        """Queue a fused pose at ``t_ns`` (pass the camera frame's ``t_sample_ns``: Foxglove
        pairs annotations with the image by timestamp). ``segments``: segment -> wxyz (segment ->
        world); ``joints3d``: joint -> xyz m. Writes /tf, /skeleton, /fusion/pose; with
        ``joints2d`` (joint -> (u, v) px) also /camera/annotations and /vision/joints2d.
        ``gates``: joint -> {accepted, appearance_ok, position_ok, distances_ok,
        appearance_change, position_diff_px, distances_change_px, used, refused_by,
        measured_by}."""
        ok = self._put(_POSE, (t_ns, dict(segments), dict(joints3d), gates))
        if joints2d is not None:
            ok = self.write_joints2d(t_ns, joints2d, confidence, predicted, gates, camera) and ok
        return ok

    def write_joints2d(self, t_ns: int, joints2d: Mapping[str, Sequence[float]],
                       confidence: Mapping[str, float] | None = None,
                       predicted: Mapping[str, Sequence[float]] | None = None,
                       gates: Mapping[str, Mapping[str, Any]] | None = None,
                       camera: str = "camera") -> bool:
        """Queue tracked 2D joints (pixels) with confidence, IMU prediction and gate decisions."""
        return self._put(_J2D, (t_ns, camera, dict(joints2d), confidence, predicted, gates))

    def write_event(self, event: DriverEvent) -> bool:
        """Queue a driver event for ``/events``."""
        return self._put(_EVENT, event)

    def sources_ended(self, topics: Iterable[str], why: str) -> None:
        """Say that ``topics`` go quiet on purpose from now until the recorder stops (a
        capture that ended while the log stays open for results, a device closed by the
        operator): their silence is not a ``topic_silent`` warning, and the log gets one
        ``sources_ended`` info line naming them and ``why``. Messages still queued for them
        are written as usual. Raises ValueError for an empty ``why``."""
        self._excuse("sources_ended", topics, why)

    def offline_topics(self, topics: Iterable[str], why: str) -> None:
        """Say that ``topics`` are written from now on at the pace of an offline computation
        over a captured session (the demo's fusion over its capture: a frame's results when
        that frame is processed, a camera solve taking a second or two), not at their nominal
        rate: a gap between their messages is not a ``topic_silent`` warning, and the log gets
        one ``offline_topics`` info line naming them and ``why``. Their messages' times are the
        capture's, as always. Raises ValueError for an empty ``why``."""
        self._excuse("offline_topics", topics, why)

    def _excuse(self, code: str, topics: Iterable[str], why: str) -> None:
        """Queue ``topics`` to be left out of the silence watch, said in one ``code`` line."""
        if not why.strip():
            raise ValueError(f"{code} needs a reason (it goes into /diagnostics)")
        with self._ended_lock:
            self._ended_pending.append((code, tuple(topics), why, self._clock()))

    def write_clock_fit(self, source: str, t_ns: int, offset_ns: int, drift_ppm: float,
                        residual_ns: float, n_points: int, ok: bool = True) -> bool:
        """Queue a clock fit (node clock -> host clock) for ``/clock/fit``."""
        return self._put(_CLOCK, (source, t_ns, offset_ns, drift_ppm, residual_ns, n_points, ok))

    def write_sync_exchange(self, source: str, exchange: SyncExchange) -> bool:
        """Queue one raw clock-sync round trip for ``/clock/sync`` (what
        :func:`edge.clock.refit` needs to redo the fits offline; read them back with
        :func:`edge.recorder.reading.read_sync_exchanges`)."""
        return self._put(_SYNC, (source, exchange))

    def write_dropout(self, topic: str, count: int, t_first_ns: int, t_last_ns: int,
                      reason: str = "device", source: str = "") -> bool:
        """Queue a dropout noticed upstream (a node's sequence gap, a camera's missed frames)."""
        return self._put(_DROP, (topic, source, count, t_first_ns, t_last_ns, reason))

    def write_log(self, level: str, text: str, name: str = "kinefuse",
                  t_ns: int | None = None) -> bool:
        """Queue a log line for ``/log`` (level debug|info|warning|error|fatal)."""
        if level.lower() not in E.LOG_LEVELS:
            raise ValueError(f"unknown log level {level!r}; accepted: {', '.join(E.LOG_LEVELS)}")
        return self._put(_LOG, (level, text, name, self._clock() if t_ns is None else t_ns))

    def set_camera_calibration(self, calibration: Mapping[str, Any]) -> bool:
        """Replace the latched /camera/calibration (repeated at the start of every segment)."""
        return self._put(_LATCH, ("/camera/calibration", dict(calibration)))

    def set_static_transforms(
            self, tfs: Mapping[str, tuple[str, Sequence[float], Sequence[float]]]) -> bool:
        """Replace the latched /tf_static (``child: (parent, xyz m, wxyz)``)."""
        return self._put(_LATCH, ("/tf_static", dict(tfs)))

    def poll_diagnostics(self) -> list[Diagnostic]:
        """Diagnostics since the last call (also written to the log's /diagnostics)."""
        out = []
        while self._diag_out:
            out.append(self._diag_out.popleft())
        return out

    def status(self) -> RecorderStatus:
        with self._drops_lock:
            dropped = {t: dict(r) for t, r in self._drops_total.items()}
        with self._state_lock:
            return RecorderStatus(
                running=self._thread is not None and self._thread.is_alive(),
                level=LEVEL_NAMES[self._level],
                segment=self._seg.path if self._seg is not None else None,
                finished_segments=tuple(p for p, _ in self._finished),
                written=dict(self._written), dropped=dropped, queue_depth=len(self._q),
                utc_offset_ns=self.utc_offset_ns)

    # ---------------------------------------------------------------- drops
    @staticmethod
    def _topic_of(kind: int, payload: Any) -> tuple[str, str, int]:
        """(topic, source, t_ns) of a queue item, for dropout accounting."""
        if kind == _IMU:
            return T.imu_topic(payload.node), payload.node, payload.t_recv_ns
        if kind == _FRAME:
            return "/camera/image", payload[0].camera, payload[0].t_recv_ns
        if kind == _POSE:
            return "/fusion/pose", "", payload[0]
        if kind == _J2D:
            return "/vision/joints2d", payload[1], payload[0]
        if kind == _EVENT:
            return "/events", payload.source, payload.t_ns
        if kind == _LOG:
            return "/log", payload[2], payload[3]
        if kind == _CLOCK:
            return "/clock/fit", payload[0], payload[1]
        if kind == _SYNC:
            return "/clock/sync", payload[0], payload[1].host_t4_ns
        if kind == _DROP:
            return "/dropouts", payload[1], payload[3]
        return payload[0], "", 0

    def _drop_now(self, kind: int, payload: Any, reason: str) -> None:
        if kind == _IMUS:
            for sample in payload:
                self._drop_now(_IMU, sample, reason)
            return
        topic, source, t = self._topic_of(kind, payload)
        self._count_drop(topic, source, t, reason)

    def _count_drop(self, topic: str, source: str, t_ns: int, reason: str, n: int = 1) -> None:
        with self._drops_lock:
            rec = self._drops_pending.get((topic, reason))
            if rec is None:
                self._drops_pending[(topic, reason)] = [n, t_ns, t_ns, source]
            else:
                rec[0] += n
                rec[1] = min(rec[1], t_ns)
                rec[2] = max(rec[2], t_ns)
            per = self._drops_total.setdefault(topic, {})
            per[reason] = per.get(reason, 0) + n

    # ---------------------------------------------------------------- writer thread
    def _run(self) -> None:
        cfg = self.config
        flush_ns = int(cfg.flush_interval_s * 1e9)
        ret_ns = int(cfg.retention_interval_s * 1e9)
        now = self._clock()
        next_flush = now + flush_ns
        next_ret = now + ret_ns
        next_watch = now + 1_000_000_000
        q = self._q
        while True:
            n = 0
            try:
                now = self._clock()
                while q and n < 2000:
                    kind, payload = q.popleft()
                    n += 1
                    self._handle_safe(kind, payload, now)
                    if not n & 15:
                        self._maybe_rotate(now)  # a burst must not overshoot the segment size
                now = self._clock()
                if self._diag_pending:
                    self._write_diagnostics(now)
                if now >= next_flush:
                    next_flush = now + flush_ns
                    self._write_drops(now)
                    self._flush(now)
                if now >= next_ret:
                    next_ret = now + ret_ns
                    self._retention(now)
                if now >= next_watch:
                    next_watch = now + 1_000_000_000
                    self._watch_topics(now)
                self._maybe_rotate(now)
            except Exception as exc:  # the writer thread must outlive any bug in its chores
                self._diag(now, "error", "internal_error",
                           f"recorder writer: {type(exc).__name__}: {exc}")
                time.sleep(0.1)
            if n == 0:
                if self._stopping and not q:
                    break
                # Poll rather than signal per message: a condition variable notify per sample
                # costs more CPU than 10 wake-ups a second, and 0.1 s of queue (a few MB at
                # most with a raw camera) is well inside the ~1 s a power cut may cost.
                time.sleep(0.1)
        try:
            self._shutdown()
        finally:
            self._unlock()

    def _handle_safe(self, kind: int, payload: Any, now: int) -> None:
        if kind == _IMUS:
            self._handle_imus(payload, now)  # each sample's failure is its own
            return
        try:
            self._handle(kind, payload, now)
        except OSError as exc:
            topic, source, t = self._topic_of(kind, payload)
            self._count_drop(topic, source, t, "disk_full")
            self._disk_error(exc, now)
        except Exception as exc:  # a bad message must never kill the writer thread
            topic, source, t = self._topic_of(kind, payload)
            self._count_drop(topic, source, t, "invalid")
            self._diag(now, "error", "bad_message",
                       f"dropped a message for {topic}: {type(exc).__name__}: {exc}")
        finally:
            if kind == _FRAME:
                frame, jpeg = payload
                with self._qbytes_lock:
                    self._qbytes -= len(jpeg) if jpeg is not None else int(frame.image.nbytes)

    def _handle_imus(self, samples: list[ImuSample], now: int) -> None:
        """Write a :meth:`write_imus` batch: per sample exactly what ``_handle`` does for an
        ``_IMU`` entry (the same records, drops counted per sample), with the per-node
        topic, message and channel looked up once per node and one rotation check per 16
        samples as in the writer loop."""
        off = self.utc_offset_ns
        msgs = self._imu_msgs
        topics = self._imu_topics
        written = self._written
        fill = E.fill_imu_message
        writable = self._writable
        k = 0
        for p in samples:
            k += 1
            if not k & 15:
                self._maybe_rotate(now)
            node = p.node
            topic = topics.get(node)
            if topic is None:
                topic = topics[node] = T.imu_topic(node)
            try:
                seg = writable(topic, "imu", node, p.t_recv_ns, now)
                if seg is None:
                    continue
                msg = msgs.get(node)
                if msg is None:
                    msg = msgs[node] = E.imu_message(p, off)
                else:
                    fill(msg, p, off)
                seg.add(seg.channel(topic), p.t_recv_ns + off, p.t_sample_ns + off,
                        msg.SerializeToString(), p.seq)
                written[topic] = written.get(topic, 0) + 1
            except OSError as exc:
                self._count_drop(topic, node, p.t_recv_ns, "disk_full")
                self._disk_error(exc, now)
            except Exception as exc:  # a bad sample must never kill the writer thread
                self._count_drop(topic, node, p.t_recv_ns, "invalid")
                self._diag(now, "error", "bad_message",
                           f"dropped a message for {topic}: {type(exc).__name__}: {exc}")

    def _writable(self, topic: str, kind_name: str, source: str, t_ns: int,
                  now: int) -> SegmentWriter | None:
        """The open segment if ``topic`` may be written at the current level, else count a drop."""
        allows = _LEVEL_ALLOWS[self._level]
        if allows is not None and kind_name not in allows:
            self._count_drop(topic, source, t_ns, "disk_full")
            return None
        seg = self._seg
        if seg is None:
            if now >= self._reopen_after_ns:
                try:
                    self._open_segment(now)
                except OSError as exc:
                    self._disk_error(exc, now)
            seg = self._seg
            if seg is None:
                self._count_drop(topic, source, t_ns, "disk_full")
                return None
        self._last_seen[topic] = now
        return seg

    def _count(self, topic: str, n: int = 1) -> None:
        self._written[topic] = self._written.get(topic, 0) + n

    def _handle(self, kind: int, p: Any, now: int) -> None:
        off = self.utc_offset_ns
        if kind == _IMU:
            topic = T.imu_topic(p.node)
            seg = self._writable(topic, "imu", p.node, p.t_recv_ns, now)
            if seg is None:
                return
            msg = self._imu_msgs.get(p.node)
            if msg is None:  # one message per node, refilled (only this thread uses them)
                msg = self._imu_msgs[p.node] = E.imu_message(p, off)
            else:
                E.fill_imu_message(msg, p, off)
            seg.add(seg.channel(topic), p.t_recv_ns + off, p.t_sample_ns + off,
                    msg.SerializeToString(), p.seq)
            self._count(topic)
        elif kind == _FRAME:
            self._handle_frame(p[0], p[1], now)
        elif kind == _POSE:
            t_ns, segments, joints3d, gates = p
            seg = self._writable("/fusion/pose", "pose", "", t_ns, now)
            if seg is None:
                return
            tfs, scene, fused = E.pose_messages(t_ns, segments, joints3d, gates, off)
            for topic, msg in (("/tf", tfs), ("/skeleton", scene), ("/fusion/pose", fused)):
                seg.write(topic, msg, t_ns + off, t_ns + off)
                self._count(topic)
        elif kind == _J2D:
            t_ns, camera, joints2d, conf, pred, gates = p
            seg = self._writable("/vision/joints2d", "joints2d", camera, t_ns, now)
            if seg is None:
                return
            ann, j2d = E.joints2d_messages(t_ns, camera, joints2d, conf, pred, gates, off)
            for topic, msg in (("/camera/annotations", ann), ("/vision/joints2d", j2d)):
                seg.write(topic, msg, t_ns + off, t_ns + off)
                self._count(topic)
        elif kind == _EVENT:
            self._write_simple("/events", "event", p.source, p.t_ns,
                               lambda: E.driver_event(p, off), now)
        elif kind == _LOG:
            level, text, name, t_ns = p
            self._write_simple("/log", "log", name, t_ns,
                               lambda: E.log_line(level, text, name, t_ns, off), now)
        elif kind == _CLOCK:
            source, t_ns, o, d, r, npts, ok = p
            self._write_simple("/clock/fit", "clock", source, t_ns,
                               lambda: E.clock_fit(source, t_ns, o, d, r, npts, ok, off), now)
        elif kind == _SYNC:
            source, ex = p
            self._write_simple("/clock/sync", "clock", source, ex.host_t4_ns,
                               lambda: E.sync_exchange(source, ex.boot, ex.host_t1_ns,
                                                       ex.node_t2_us, ex.node_t3_us,
                                                       ex.host_t4_ns, off), now)
        elif kind == _DROP:
            topic, source, count, t0, t1, reason = p
            self._write_simple("/dropouts", "dropout", source, t1,
                               lambda: E.dropout(topic, source, count, t0, t1, reason, t1, off),
                               now)
        elif kind == _LATCH:
            topic, value = p
            t_ns = now
            msg = (E.camera_calibration(value, t_ns, off, self.config.camera_frame_id)
                   if topic == "/camera/calibration"
                   else E.static_transforms(value, t_ns, off))
            self._latched[topic] = msg
            self._write_simple(topic, "static", "", t_ns, lambda: msg, now)

    def _write_simple(self, topic: str, kind_name: str, source: str, t_ns: int,
                      make: Callable[[], Any], now: int) -> None:
        seg = self._writable(topic, kind_name, source, t_ns, now)
        if seg is None:
            return
        seg.write(topic, make(), t_ns + self.utc_offset_ns, t_ns + self.utc_offset_ns)
        self._count(topic)

    def _handle_frame(self, frame: Frame, jpeg: bytes | None, now: int) -> None:
        off = self.utc_offset_ns
        raw = self.config.video_format == "raw"
        topic = "/camera/image_raw" if raw else "/camera/image"
        seg = self._writable(topic, "video", frame.camera, frame.t_recv_ns, now)
        if seg is None:
            return
        if raw:
            img = E.raw_image(frame, off, self.config.camera_frame_id)
        else:
            if jpeg is None:
                import cv2

                ok, buf = cv2.imencode(".jpg", frame.image,
                                       [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality])
                if not ok:
                    raise ValueError(f"JPEG encoding failed for frame {frame.seq}")
                jpeg = buf.tobytes()
            img = E.compressed_image(frame, jpeg, off, self.config.camera_frame_id)
        log_t, pub_t = frame.t_recv_ns + off, frame.t_sample_ns + off
        seg.write(topic, img, log_t, pub_t, frame.seq)
        seg.write("/camera/frame_info", E.frame_info(frame, "bgr8" if raw else "jpeg", off),
                  log_t, pub_t, frame.seq)
        self._count(topic)
        self._count("/camera/frame_info")

    # ---------------------------------------------------------------- diagnostics and drops
    def _diag(self, now: int, level: str, code: str, message: str) -> None:
        d = Diagnostic(now, level, code, message)
        self._diag_out.append(d)
        self._diag_pending.append(d)

    def _write_diagnostics(self, now: int) -> None:
        while self._diag_pending:
            d = self._diag_pending[0]
            try:
                seg = self._writable("/diagnostics", "diagnostic", "recorder", d.t_ns, now)
                if seg is None:
                    self._diag_pending.popleft()
                    continue
                seg.write("/diagnostics", E.log_line(d.level, f"[{d.code}] {d.message}",
                                                     "recorder", d.t_ns, self.utc_offset_ns),
                          d.t_ns + self.utc_offset_ns, d.t_ns + self.utc_offset_ns)
                self._count("/diagnostics")
                self._diag_pending.popleft()
            except OSError as exc:
                self._diag_pending.popleft()
                self._disk_error(exc, now)

    def _write_drops(self, now: int) -> None:
        with self._drops_lock:
            pending = self._drops_pending
            self._drops_pending = {}
        for (topic, reason), (count, t0, t1, source) in pending.items():
            if reason == "queue_full" and now - self._last_overflow_diag_ns > 5_000_000_000:
                self._last_overflow_diag_ns = now
                self._diag(now, "error", "queue_overflow",
                           f"writer queue full: dropped {count} messages of {topic}")
            try:
                seg = self._writable("/dropouts", "dropout", source, t1, now)
                if seg is None:
                    # cannot write now: keep it pending (the counts in status() are already in)
                    with self._drops_lock:
                        self._merge_pending(topic, reason, count, t0, t1, source)
                    continue
                seg.write("/dropouts", E.dropout(topic, source, count, t0, t1, reason, now,
                                                 self.utc_offset_ns),
                          now + self.utc_offset_ns, now + self.utc_offset_ns)
                self._count("/dropouts")
            except OSError as exc:
                with self._drops_lock:
                    self._merge_pending(topic, reason, count, t0, t1, source)
                self._disk_error(exc, now)
        # the drop of a /dropouts record itself is not re-counted (it would never converge)
        with self._drops_lock:
            self._drops_pending.pop(("/dropouts", "disk_full"), None)

    def _merge_pending(self, topic: str, reason: str, count: int, t0: int, t1: int,
                       source: str) -> None:
        rec = self._drops_pending.get((topic, reason))
        if rec is None:
            self._drops_pending[(topic, reason)] = [count, t0, t1, source]
        else:
            rec[0] += count
            rec[1] = min(rec[1], t0)
            rec[2] = max(rec[2], t1)

    def _watch_topics(self, now: int) -> None:
        """A topic with an expected rate that goes quiet (a dead reader thread, an unplugged
        node) gets a warning; its return gets an info line. Topics named to
        :meth:`sources_ended` or :meth:`offline_topics` are left out (one info line says so)."""
        with self._ended_lock:
            ended, self._ended_pending = self._ended_pending, []
        for code, topics, why, t_ns in ended:
            self._ended.update(topics)
            said = ("their silence from now on is expected" if code == "sources_ended" else
                    "written at the processing's pace from now on, not at their rate")
            self._diag(t_ns, "info", code, f"{', '.join(topics) or 'no topics'}: {why} ({said})")
        for topic, last in list(self._last_seen.items()):
            if topic in self._ended:
                continue
            try:
                spec = T.lookup(topic)
            except KeyError:
                continue
            if spec.rate_hz <= 0:
                continue
            limit = max(self.config.silence_s, 5.0 / spec.rate_hz)
            quiet = (now - last) / 1e9
            if quiet > limit and topic not in self._silent:
                if self._level and spec.kind not in (_LEVEL_ALLOWS[self._level] or ()):
                    continue  # we stopped it ourselves
                self._silent.add(topic)
                self._diag(now, "warning", "topic_silent",
                           f"no messages on {topic} for {quiet:.1f} s "
                           f"(expected {spec.rate_hz:g} Hz)")
            elif quiet <= limit and topic in self._silent:
                self._silent.discard(topic)
                self._diag(now, "info", "topic_back", f"messages on {topic} again")

    # ---------------------------------------------------------------- segments
    def _segment_path(self) -> Path:
        return self.config.directory / (
            f"{self.session_id}_{self._seg_index:03d}.mcap{ACTIVE_SUFFIX}")

    def _open_segment(self, now: int) -> None:
        cfg = self.config
        path = self._segment_path()
        while path.exists() or Path(str(path)[: -len(ACTIVE_SUFFIX)]).exists():
            self._seg_index += 1
            path = self._segment_path()
        seg = SegmentWriter(path, self._fs, chunk_size=cfg.chunk_size_bytes,
                            compression=cfg.compression, t_open_ns=now)
        try:
            self._write_preamble(seg, now)
            seg.flush(fsync=True)  # schemas and channels on disk at once: salvage needs them
        except OSError:
            seg.abandon()
            self._salvage_quietly(seg)
            raise
        with self._state_lock:
            self._seg = seg
            self._seg_index += 1

    def _write_preamble(self, seg: SegmentWriter, now: int) -> None:
        cfg, md, off = self.config, self.metadata, self.utc_offset_ns
        other_video = "/camera/image" if cfg.video_format == "raw" else "/camera/image_raw"
        for spec in T.TOPICS:
            if spec.logged and spec.topic != other_video:
                seg.channel(spec.topic)
        seg.metadata("kinefuse.session", {
            "session_id": self.session_id,
            "segment_index": str(self._seg_index),
            "device_name": md.device_name,
            "mono_anchor_ns": str(self.mono_anchor_ns),
            "utc_anchor_ns": str(self.utc_anchor_ns),
            "utc_offset_ns": str(off),
            "utc_anchor_iso": datetime.fromtimestamp(self.utc_anchor_ns / 1e9, UTC).isoformat(),
            "time_convention": "log_time = receive time, publish_time = sample time; "
                               "UTC = host monotonic + utc_offset_ns",
            "video_format": cfg.video_format,
        })
        software = {"kinefuse": __version__, "python": platform.python_version(),
                    "platform": platform.platform()}
        try:
            from importlib.metadata import version

            software["mcap"] = version("mcap")
            software["protobuf"] = version("protobuf")
        except Exception:  # metadata lookup is best effort
            pass
        software.update({str(k): str(v) for k, v in md.software.items()})
        seg.metadata("kinefuse.versions", {**software,
                                           **{f"firmware.{k}": str(v)
                                              for k, v in md.firmware.items()}})
        if md.rig:
            seg.metadata("kinefuse.rig", _flat_map(md.rig))
        if md.subject is not None:
            subj = (asdict(md.subject) if is_dataclass(md.subject)
                    and not isinstance(md.subject, type) else dict(md.subject))
            seg.metadata("kinefuse.subject", _flat_map(subj))
        if md.calibration:
            seg.metadata("kinefuse.calibration", _flat_map(md.calibration))
        if md.config_text is not None:
            seg.attachment(md.config_name, "application/toml", md.config_text.encode(),
                           self.utc_anchor_ns)
        # latched topics: the metadata values, unless updated since
        if md.camera_calibration is not None and "/camera/calibration" not in self._latched:
            self._latched["/camera/calibration"] = E.camera_calibration(
                md.camera_calibration, self.mono_anchor_ns, off, cfg.camera_frame_id)
        if md.static_transforms and "/tf_static" not in self._latched:
            self._latched["/tf_static"] = E.static_transforms(md.static_transforms,
                                                              self.mono_anchor_ns, off)
        for topic, msg in self._latched.items():
            seg.write(topic, msg, now + off, now + off)
            self._count(topic)
        seg.write("/diagnostics", E.log_line("info", f"[segment] {seg.path.name} opened",
                                             "recorder", now, off), now + off, now + off)
        self._count("/diagnostics")

    def _flush(self, now: int) -> None:
        seg = self._seg
        if seg is None:
            return
        try:
            seg.flush(fsync=True)
        except OSError as exc:
            self._disk_error(exc, now)

    def _maybe_rotate(self, now: int) -> None:
        seg = self._seg
        if seg is None:
            return
        cfg = self.config
        if (seg.size < cfg.effective_segment_max_bytes
                and now - seg.t_open_ns < cfg.segment_max_s * 1e9):
            return
        self._finish_segment(now)
        if not self._stopping or self._q:
            try:
                self._open_segment(now)
            except OSError as exc:
                self._disk_error(exc, now)

    def _finish_segment(self, now: int) -> None:
        seg = self._seg
        if seg is None:
            return
        with self._state_lock:
            self._seg = None
        try:
            final = seg.finish()
        except OSError as exc:
            seg.abandon()
            self._disk_error(exc, now)
            self._salvage_quietly(seg)
            return
        try:
            size = self._fs.size(final)
        except OSError:
            size = 0
        with self._state_lock:
            self._finished.append((final, size))

    def _make_reserve(self) -> None:
        n = self.config.reserve_bytes
        if not n:
            return
        path = self.config.directory / RESERVE_NAME
        try:
            if path.exists() and self._fs.size(path) >= n:
                return
            self._fs.reserve(path, n)
        except OSError as exc:
            self._diag(self._clock(), "warning", "reserve_failed",
                       f"cannot keep {n} bytes in reserve for finishing segments: {exc}")

    def _release_reserve(self) -> bool:
        path = self.config.directory / RESERVE_NAME
        try:
            self._fs.remove(path)
        except OSError:
            return False
        self._diag(self._clock(), "warning", "reserve_released",
                   f"released the {self.config.reserve_bytes} byte reserve to finish a segment "
                   "on a full disk")
        return True

    def _salvage(self, path: Path) -> SalvageResult:
        """salvage(), retried once after releasing the reserve when the disk is full."""
        try:
            return salvage(path)
        except OSError as exc:
            if exc.errno not in (errno.ENOSPC, errno.EDQUOT) or not self._release_reserve():
                raise
            return salvage(path)

    def _salvage_quietly(self, seg: SegmentWriter) -> None:
        """Make an abandoned segment valid and account for the messages its lost chunk held."""
        now = self._clock()
        sent = seg.topic_counts()
        try:
            res = self._salvage(seg.path)
        except (OSError, SalvageError) as exc:
            self._diag(now, "error", "salvage_failed",
                       f"{seg.path.name} left as .active ({exc}); it is salvaged at next start")
            return
        with self._state_lock:
            self._finished.append((res.path, res.kept_bytes))
        lost_total = 0
        for topic, n in sent.items():
            lost = n - res.topic_counts.get(topic, 0)
            if lost > 0:
                lost_total += lost
                self._written[topic] = self._written.get(topic, 0) - lost
                self._count_drop(topic, "", now, "disk_full", lost)
        self._diag(now, "error", "segment_abandoned",
                   f"{seg.path.name} closed after a write error and salvaged: "
                   f"{res.messages} messages kept, {lost_total} in its unfinished chunk lost")

    def _shutdown(self) -> None:
        now = self._clock()
        self._write_drops(now)
        self._write_diagnostics(now)
        self._finish_segment(now)

    # ---------------------------------------------------------------- disk handling
    def _set_level(self, level: int, now: int, why: str) -> None:
        old = self._level
        if level == old:
            return
        self._level = level
        self._level_changed_ns = now
        if level > old:
            for lv in range(old + 1, level + 1):
                self._diag(now, "error", f"disk_level_{LEVEL_NAMES[lv]}",
                           f"{_LEVEL_MESSAGES[lv]} ({why})")
        else:
            self._diag(now, "info", "disk_level_all" if level == 0 else
                       f"disk_level_{LEVEL_NAMES[level]}", f"{_LEVEL_MESSAGES[0]} ({why})")
            self._silent.clear()
            for topic in self._last_seen:  # topics we stopped ourselves are not "silent"
                self._last_seen[topic] = now
            if level == 0:
                self._make_reserve()

    def _disk_error(self, exc: OSError, now: int) -> None:
        seg = self._seg
        with self._state_lock:
            self._seg = None
        if seg is not None:
            seg.abandon()
            self._salvage_quietly(seg)
        self._reopen_after_ns = now + 1_000_000_000
        self._set_level(min(3, self._level + 1), now, f"write failed: {exc}")

    def _scan_finished(self) -> None:
        found = []
        for p in self.config.directory.glob(f"{self.config.name}_*.mcap"):
            try:
                st = p.stat()
            except OSError:
                continue
            found.append((st.st_mtime, p.name, p, st.st_size))
        found.sort()
        known = {p for p, _ in self._finished}
        self._finished = [(p, size) for _, _, p, size in found if p not in known] + self._finished

    def _salvage_leftovers(self) -> None:
        now = self._clock()
        for p in sorted(self.config.directory.glob(f"*.mcap{ACTIVE_SUFFIX}")):
            try:
                res = self._salvage(p)
            except (OSError, SalvageError) as exc:
                self._diag(now, "error", "salvage_failed", f"could not salvage {p.name}: {exc}")
                continue
            self._diag(now, "warning", "salvaged",
                       f"salvaged {p.name} -> {res.path.name}: {res.messages} messages in "
                       f"{res.chunks} chunks kept, {res.lost_bytes} bytes of an unfinished "
                       f"chunk lost")

    def _retention(self, now: int) -> None:
        cfg = self.config
        try:
            free = self._fs.free_bytes(cfg.directory)
        except OSError:
            return
        active = self._seg.size if self._seg is not None else 0
        total = sum(s for _, s in self._finished) + active
        floor, cap = cfg.free_space_floor_bytes, cfg.total_size_cap_bytes
        while self._finished and ((floor and free < floor) or (cap and total > cap)):
            path, size = self._finished[0]
            try:
                self._fs.remove(path)
            except FileNotFoundError:
                pass
            except OSError as exc:
                self._diag(now, "error", "retention_failed", f"cannot delete {path.name}: {exc}")
                break
            with self._state_lock:
                self._finished.pop(0)
            free += size
            total -= size
            self._diag(now, "info", "retention_deleted",
                       f"deleted {path.name} ({size / 1e6:.1f} MB) to keep "
                       + ("the free-space floor" if floor and free - size < floor
                          else "the total size cap"))
        want = 0
        if floor:
            if free < floor // 8:
                want = 3
            elif free < floor // 2:
                want = 2
            elif free < floor:
                want = 1
        if want > self._level:
            self._set_level(want, now, f"{free / 1e6:.0f} MB free, floor "
                                       f"{floor / 1e6:.0f} MB, nothing left to delete")
        elif (want < self._level and (not floor or free > floor * 1.25)
              and now - self._level_changed_ns > cfg.resume_after_s * 1e9):
            self._set_level(want, now, f"{free / 1e6:.0f} MB free")


def degrade_order() -> tuple[str, ...]:
    """The order in which a full disk stops topic kinds (for docs and tests)."""
    out: list[str] = []
    everything = {t.kind for t in T.TOPICS}
    for allows in _LEVEL_ALLOWS[1:]:
        assert allows is not None
        for k in sorted(everything - allows):
            if k not in out:
                out.append(k)
    return tuple(out)

