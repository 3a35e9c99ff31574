"""The edge service: readers -> time-ordered bus -> recorder (always) and fusion loop (live).

Threads::

    reader-<device> (one per device, supervised)  --deliver-->  inbox (bounded, dropouts logged)
    bus       inbox -> ReorderBuffer (t_sample_ns) -> recorder.write_* (time order) ; health
              inbox -> fusion feeder (arrival order; a frame once the IMUs are near its time)
    fusion    feeder -> engine.on_imu / engine.on_frame -> recorder.write_pose
    monitor   (the caller's thread, :meth:`Service.run`): supervision, health, sd_notify, status
    status    UNIX socket answering ``kinefuse status`` with the latest snapshot (JSON)

Latency and CPU: the fusion gets a frame as soon as every active IMU has delivered samples
within ``fusion_imu_lead_ms`` of its time (at most ``fusion_imu_wait_ms`` after it arrived),
not once every IMU has passed it; the engine carries the missing few ms forward by the gyro
rates (:meth:`edge.service.fusion.LiveFusion.orientations_at`, logged as ``fusion`` INFO
events). Only such a frame makes the IMU readers read at once (:class:`ImuDemand`); otherwise
they coalesce up to ``imu_coalesce_s``, and the bus collects on its 50 ms tick: recording alone
wakes nothing early (its reorder window is widened to cover the coalescing).

The fusion may fall behind: the feeder keeps at most one frame waiting and replaces it by the
newer one, so a slow or stalled fusion skips frames (each skip is recorded as a ``fusion`` DROPS
event) while recording goes on untouched. ``fusion.cpu_budget_pct`` caps the fusion's CPU share
(after a frame that took c s of the fusion thread's CPU it takes no frame for
c (100/budget - 1) s), so a pipeline slower than the camera cannot take the whole board; IMU
samples are always fused.
A failing reader is restarted with backoff by its supervisor without stopping the others.
:meth:`Service.request_stop` (SIGTERM/SIGINT) drains what is buffered into the recorder and
finishes the active segment.

The recorder and the fusion engine are injected (:class:`ServiceParts`), so the same loop runs
against the real MCAP recorder and pipeline, against the simulated rig, and against fakes in tests.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import shutil
import signal
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np

from drivers.base import Driver
from edge.clock import SyncExchange
from edge.config import Config
from edge.service.bus import ReorderBuffer
from edge.service.health import HealthLimits, HealthMonitor, HealthReport, expected_rate_hz
from edge.service.memory import HeapTrimmer
from edge.service.readers import Backoff, DeviceReader, ImuDemand, Item
from edge.service.sdnotify import Notifier, watchdog_period_s
from edge.types import DriverEvent, EventKind, Frame, ImuSample

NS = 1_000_000_000
#: The bus's longest sleep: IMU samples wait at most this long in the inbox (nothing needs them
#: sooner; a frame, or a delivery while a frame waits for the IMUs, wakes the bus at once)
_BUS_TICK_S = 0.05
#: the same while recording alone (the IMU readers deliver every ~0.25 s then; nothing waits)
_BUS_TICK_RECORD_S = 0.1
#: a frame is decoded ahead when the fusion's CPU-budget rest ends within this (s): a frame waits
#: ~14 ms (median, this rig) in the bus for the IMUs, so such a frame is taken, not skipped
_DECODE_AHEAD_S = 0.010
log = logging.getLogger("kinefuse.service")


def write_driver_event(rec: Any, ev: DriverEvent,
                       safe: Callable[..., Any] = lambda fn, *args: fn(*args)) -> bool:
    """Write one driver event through the recorder ``rec``: a clock fit as its raw exchange
    (/clock/sync: an offline edge.clock.refit needs every one) and the fit (/clock/fit),
    anything else (and a clock event without a fit) to /events. ``safe(fn, *args)`` makes each
    write (the service passes one that logs a failed write and goes on). Recorders without the
    clock writers (test fakes) skip those records. Returns True when the event was written as a
    clock fit."""
    if ev.kind is EventKind.CLOCK_FIT:
        ex = ev.data.get("exchange")
        write_ex = getattr(rec, "write_sync_exchange", None)
        if isinstance(ex, Mapping) and write_ex is not None:
            try:
                exchange = SyncExchange.from_dict(dict(ex))
            except (KeyError, TypeError, ValueError):
                exchange = None  # a driver's malformed event: still logged below
            if exchange is not None:
                safe(write_ex, ev.source, exchange)
        fit = ev.data.get("fit")
        write_fit = getattr(rec, "write_clock_fit", None)
        if isinstance(fit, Mapping) and write_fit is not None:
            safe(write_fit, ev.source, ev.t_ns, int(fit.get("offset_ns", 0)),
                 float(fit.get("skew_ppm", 0.0)),
                 float(fit.get("residual_rms_ns", float("nan"))),
                 int(fit.get("n_used", 0)), bool(fit.get("skew_fitted", True)))
            return True
    safe(rec.write_event, ev)
    return False


class ServiceError(Exception):
    """The service could not start (no recorder, bad status socket path, ...)."""


class RecorderLike(Protocol):
    """What the service needs of :class:`edge.recorder.Recorder`."""

    def start(self) -> Any: ...
    def write_imu(self, sample: ImuSample) -> Any: ...
    def write_frame(self, frame: Frame, jpeg_bytes: bytes | None = None) -> Any: ...
    def write_event(self, event: DriverEvent) -> Any: ...
    def stop(self) -> Any: ...


class FusionEngine(Protocol):
    """The fusion as the service drives it: every IMU sample in time order, and the frames it
    has time for. ``on_frame`` returns the fused result for that frame (or None while it
    initialises); the service hands results to ``publish``."""

    def on_imu(self, sample: ImuSample) -> None: ...
    def on_frame(self, frame: Frame) -> Any: ...


@dataclass
class ServiceParts:
    """Everything the service loop is built from (injected so tests can substitute pieces).

    ``open_driver(name, uri)`` returns an unopened driver; ``publish(recorder, frame, result)``
    writes one fusion result; ``dropout(recorder, source, count, t_first_ns, t_last_ns,
    reason)`` records lost samples (the service's inbox overflow)."""

    recorder: RecorderLike
    open_driver: Callable[[str, str], Driver[Any]]
    engine: FusionEngine | None = None
    publish: Callable[[RecorderLike, Frame, Any], None] | None = None
    dropout: Callable[[RecorderLike, str, int, int, int, str], None] | None = None
    notifier: Notifier = field(default_factory=Notifier)
    clock_ns: Callable[[], int] = time.monotonic_ns
    backoff: Backoff = field(default_factory=Backoff)
    limits: HealthLimits | None = None


def default_open_driver(name: str, uri: str) -> Driver[Any]:
    from drivers.registry import open_camera, open_imu

    return open_camera(uri) if name == "camera" else open_imu(uri)


# --- the fusion feeder: bounded, frames skipped rather than queued -------------------------------
class SkippedFrame(NamedTuple):
    """What is kept of a frame the fusion skipped until it is logged: not the frame (a decoded
    720x576 frame is 1.2 MB, and a stall skips 25 a second)."""

    seq: int
    t_sample_ns: int


class FusionFeeder:
    """Between the bus and the fusion thread. IMU samples queue (up to ``max_imu``, about 5 s of
    the full rig, so a stuck fusion holds a few MB at most; beyond that the oldest are skipped
    too, and recorded as skipped); at most ``max_frames`` frames wait, a newer one replaces the
    oldest waiting one. Thread-safe."""

    def __init__(self, max_frames: int = 1, max_imu: int = 6_000) -> None:
        self._items: deque[Item | None] = deque()
        self._frames = 0
        self._max_frames = max_frames
        self._max_imu = max_imu
        self._imu = 0
        self._cond = threading.Condition()
        self.skipped_frames = 0
        self.skipped_imu = 0
        self._pending_skips: list[SkippedFrame] = []
        self._pending_imu_skips = 0

    def put(self, item: Item) -> None:
        with self._cond:
            if isinstance(item, Frame):
                if self._frames >= self._max_frames:
                    for i, old in enumerate(self._items):
                        if isinstance(old, Frame):
                            self._items[i] = None  # tombstone keeps the IMU order intact
                            self._frames -= 1
                            self.skipped_frames += 1
                            self._pending_skips.append(SkippedFrame(old.seq, old.t_sample_ns))
                            break
                self._frames += 1
            else:
                if self._imu >= self._max_imu:
                    while self._items:
                        old = self._items.popleft()
                        if isinstance(old, Frame):
                            self._frames -= 1
                            self.skipped_frames += 1
                            self._pending_skips.append(SkippedFrame(old.seq, old.t_sample_ns))
                        elif old is not None:
                            self._imu -= 1
                            self.skipped_imu += 1
                            self._pending_imu_skips += 1
                            break
                self._imu += 1
            self._items.append(item)
            self._cond.notify()

    def get(self, timeout_s: float) -> Item | None:
        with self._cond:
            deadline = time.monotonic() + timeout_s
            while True:
                while self._items:
                    item = self._items.popleft()
                    if item is None:
                        continue
                    if isinstance(item, Frame):
                        self._frames -= 1
                    else:
                        self._imu -= 1
                    return item
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def skip(self, frame: Frame) -> None:
        """The fusion thread declined ``frame`` (CPU budget): count and record it as skipped."""
        with self._cond:
            self.skipped_frames += 1
            self._pending_skips.append(SkippedFrame(frame.seq, frame.t_sample_ns))

    def take_skips(self) -> tuple[list[SkippedFrame], int]:
        """Frames and IMU samples skipped since the last call (to record them)."""
        with self._cond:
            frames, self._pending_skips = self._pending_skips, []
            imu, self._pending_imu_skips = self._pending_imu_skips, 0
            return frames, imu

    def __len__(self) -> int:
        with self._cond:
            return self._imu + self._frames


@dataclass(frozen=True)
class ServiceCounters:
    received: dict[str, int]
    recorded: dict[str, int]
    inbox_dropped: dict[str, int]
    fused_frames: int
    skipped_frames: int
    skipped_imu: int
    fusion_errors: int
    late: int
    events: int


class Service:
    """One process that records and (optionally) fuses. Use :meth:`run` in the main thread, or
    :meth:`start` / :meth:`poll` / :meth:`shutdown` to drive it step by step (tests, bench)."""

    def __init__(self, cfg: Config, parts: ServiceParts, *, fuse: bool | None = None,
                 inbox_max_imu: int = 50_000, inbox_max_frames: int = 50,
                 imu_coalesce_s: float = 0.25, fusion_imu_lead_ms: float = 15.0,
                 fusion_imu_wait_ms: float = 20.0) -> None:
        self.cfg = cfg
        self.parts = parts
        self.fuse = cfg.fusion.enabled if fuse is None else fuse
        if self.fuse and parts.engine is None:
            raise ServiceError("fusion is enabled but no fusion engine was given")
        self._clock = parts.clock_ns
        self._stop = threading.Event()
        self._drain = threading.Event()  # readers are done: the bus flushes and ends
        self._bus_done = threading.Event()  # the bus has ended: fusion finishes its queue
        self._tail_until = float("inf")
        self._lock = threading.Lock()  # counters, health, latencies
        self._inbox: deque[tuple[str, Item]] = deque()
        self._events_in: deque[DriverEvent] = deque(maxlen=10_000)
        self._inbox_cond = threading.Condition()
        if fusion_imu_lead_ms < 0 or fusion_imu_wait_ms < 0:
            raise ServiceError(f"fusion_imu_lead_ms {fusion_imu_lead_ms} and fusion_imu_wait_ms "
                               f"{fusion_imu_wait_ms} must be >= 0")
        #: a frame goes to the fusion once every active IMU has delivered samples within this
        #: of its time (the engine extrapolates the rest: LiveFusion.orientations_at), or ...
        #: The default, 15 ms, is one 3-sample SAMPLE frame at 225 Hz (13.3 ms) and the link:
        #: what a node's newest arrived sample can lag a frame by without anything missing
        #: beyond the frame in flight (25 ms measured the same wait here, p50 3 ms, with the
        #: worst node carried up to 22 ms at p99 instead of <= 15)
        self._fusion_lead_ns = int(round(fusion_imu_lead_ms * 1e6))
        #: ... at the latest this long after it reached the host
        self._fusion_wait_ns = int(round(fusion_imu_wait_ms * 1e6))
        #: a frame not yet handed to the fusion, then the items that arrived after it (bus thread)
        self._fusion_pending: list[Item] = []
        #: the sample time an IMU delivery must reach to wake the bus for a pending frame
        #: (None: nothing pending); written under _inbox_cond
        self._fusion_wake_ns: int | None = None
        self._bus_kick = False  # something urgent is in the inbox (under _inbox_cond)
        self._extrap = self._new_extrap(self._clock())  # fusion thread: see _note_extrapolation
        #: fused frames logged as extrapolated so far (in /events; the fusion thread counts)
        self.extrapolated_frames = 0
        self._inbox_imu = 0
        self._inbox_frames = 0
        self._inbox_max_imu = inbox_max_imu
        self._inbox_max_frames = inbox_max_frames
        self._drop_pending: dict[str, list[int]] = {}  # source -> [count, t_first, t_last]
        window_ns = int(cfg.service.reorder_window_ms * 1e6)
        if not self.fuse:
            # Recording alone asks no IMU reader for promptness, so each delivers once per
            # coalescing period (imu_coalesce_s) and the bus takes it on its tick: a source
            # is silent for up to about their sum, and a shorter window would count it as
            # gone and release the others past it (out of order, "late"). Holds ~0.55 s.
            window_ns = max(window_ns, int((imu_coalesce_s + 3 * _BUS_TICK_RECORD_S) * NS))
        self._bus = ReorderBuffer[tuple[str, Item]](window_ns)
        self._feeder = FusionFeeder()
        self._skip_frames: list[SkippedFrame] = []
        self._skip_imu = 0
        self._last_skip_event_ns = 0
        self._received: dict[str, int] = {}
        self._recorded: dict[str, int] = {}
        self._dropped: dict[str, int] = {}
        self._fused = 0
        self._fusion_errors = 0
        self._events = 0
        self.latencies_ns: deque[int] = deque(maxlen=100_000)
        #: per fused frame, ns after its t_recv_ns: (released by the bus, fusion step started,
        #: pose handed to the recorder): where a frame's latency goes
        self.latency_parts_ns: deque[tuple[int, int, int]] = deque(maxlen=100_000)
        self._released_ns: dict[int, int] = {}  # id(frame) -> bus release time (fusion only)
        self._threads: list[threading.Thread] = []
        self._status_sock: socket.socket | None = None
        self._status: dict[str, Any] = {"state": "starting"}
        self._report: HealthReport | None = None
        self._cpu_last: tuple[float, float] | None = None
        self._last_health_ns = 0
        self._last_watchdog_ns = 0
        self._ready = False
        self._started_ns = 0
        self._warned: set[str] = set()  # names of the failing checks already logged
        self._warned_writes: set[str] = set()

        now = self._clock()
        names = list(cfg.device_uris())
        self._received = dict.fromkeys(names, 0)
        self._recorded = dict.fromkeys(names, 0)
        self._dropped = dict.fromkeys(names, 0)
        rates: dict[str, tuple[str, float]] = {}
        fps = cfg.camera.fps * (2 if cfg.camera.deinterlace == "bob" else 1) if cfg.camera else None
        for name in names:
            rates[name] = expected_rate_hz(name, fps)
        if self.fuse:
            rates["fusion"] = expected_rate_hz("fusion", fps)
        limits = parts.limits or HealthLimits(
            min_free_mb=cfg.recorder.keep_free_mb, stall_s=cfg.service.watchdog_s,
            fusion_stall_s=max(60.0, 6 * cfg.service.watchdog_s))
        loops = ("bus", "fusion") if self.fuse else ("bus",)
        self.health = HealthMonitor(rates, loops, limits, now)
        # The IMU readers (and serial drivers) coalesce up to imu_coalesce_s (most of their
        # CPU is per wake-up) unless a camera frame waits in the bus for them to pass its time
        # (the bus says so through this demand): nothing else needs IMU samples sooner (the
        # recorder writes them, the fusion uses them up to the next frame's time).
        self._imu_demand = ImuDemand()
        self._fusion_busy = False  # a frame's step is running (fusion thread writes it)
        self._next_frame_s = 0.0  # monotonic s before which the fusion takes no frame (budget)
        # the heaps keep freed frames and temporaries (fast, edge.service.memory); what a
        # transient backlog left is given back once the resident size rises above its level
        self._trimmer = HeapTrimmer()
        self.readers = {
            name: DeviceReader(name, uri, functools.partial(parts.open_driver, name, uri),
                               self._deliver, self._on_event, log=log, backoff=parts.backoff,
                               clock_ns=self._clock,
                               demand=self._imu_demand if name != "camera" else None,
                               coalesce_s=imu_coalesce_s,
                               after_deliver=self._decode_ahead if name == "camera" else None)
            for name, uri in cfg.device_uris().items()
        }

    # -- reader side (reader threads) ------------------------------------------------------------
    def _deliver(self, name: str, items: list[Item]) -> None:
        now = self._clock()
        with self._inbox_cond:
            self._received[name] = self._received.get(name, 0) + len(items)
            for it in items:
                is_frame = isinstance(it, Frame)
                full = (self._inbox_frames >= self._inbox_max_frames if is_frame
                        else self._inbox_imu >= self._inbox_max_imu)
                if full:
                    # The bus thread is not keeping up: count what is lost so it is written as
                    # a dropout record instead of vanishing.
                    d = self._drop_pending.setdefault(name, [0, it.t_sample_ns, it.t_sample_ns])
                    d[0] += 1
                    d[2] = it.t_sample_ns
                    self._dropped[name] = self._dropped.get(name, 0) + 1
                    continue
                if is_frame:
                    self._inbox_frames += 1
                else:
                    self._inbox_imu += 1
                self._inbox.append((name, it))
            # Wake the bus only for the fusion: a frame (it goes to the fusion as soon as the
            # IMUs are near its time), or IMU samples that bring this source near the time of
            # the frame pending for the fusion. Recording needs no promptness: the bus collects
            # everything else on its 50 ms tick (hundreds of wake-ups a second fewer).
            wake = self._fusion_wake_ns
            if (self.fuse and self._inbox_frames) or self._inbox_imu > 1000 or (
                    wake is not None and items and items[-1].t_sample_ns >= wake):
                self._bus_kick = True
                self._inbox_cond.notify()
        with self._lock:
            self.health.observe(name, now, len(items))

    def _decode_ahead(self, items: list[Item]) -> None:
        """Camera reader thread, after delivering: decode a lazily decoded JPEG frame
        (:class:`drivers.camera.common.JpegFrame`) the fusion is going to take (fusing, not
        busy, not resting for its CPU budget), so the decode runs while the frame waits in the
        bus for the IMUs instead of inside the fusion step's latency. Frames the fusion will
        skip are never decoded (recording needs only their bytes); a frame arriving in the last
        ``_DECODE_AHEAD_S`` of the fusion's rest is decoded, as the rest is usually over before the
        IMUs release it from the bus."""
        if (not self.fuse or self._fusion_busy
                or time.monotonic() + _DECODE_AHEAD_S < self._next_frame_s):
            return
        for it in items:
            if isinstance(it, Frame) and getattr(it, "decoded", True) is False:
                with contextlib.suppress(Exception):  # the fusion meets (and counts) it again
                    _ = it.image

    def _on_event(self, ev: DriverEvent) -> None:
        with self._inbox_cond:
            self._events_in.append(ev)  # logged on the bus's next tick (~20 clock fits a second)
        if ev.kind is EventKind.CLOCK_FIT:
            residual = clock_residual_ns(ev)
            if residual is not None:
                with self._lock:
                    self.health.observe_clock(ev.source, residual)

    def _write_event(self, ev: DriverEvent) -> None:
        """One driver event into the log (:func:`write_driver_event`); a device's lost samples
        also as /dropouts records of the source's topic."""
        if write_driver_event(self.parts.recorder, ev, self._safe):
            return
        if ev.kind is EventKind.DROPS and ev.source in self.readers:
            lost = ev.data.get("samples_lost", ev.data.get("count"))
            if isinstance(lost, int) and lost > 0:
                t1 = int(ev.data.get("t_last_ns", ev.t_ns))
                t0 = int(ev.data.get("t_first_ns", t1))
                self._record_dropout(ev.source, lost, t0, t1, "device: " + ev.message)

    # -- bus thread --------------------------------------------------------------------------------
    def _bus_loop(self) -> None:
        rec = self.parts.recorder
        tick = _BUS_TICK_S if self.fuse else _BUS_TICK_RECORD_S
        while True:
            # Only once every reader has stopped: their last deliveries must still be recorded.
            stopping = self._drain.is_set()
            with self._inbox_cond:
                if not stopping and not self._bus_kick:
                    due = self._bus.next_due_ns()
                    if self._fusion_pending:  # the latest a pending frame goes to the fusion
                        t = self._fusion_pending[0].t_recv_ns + self._fusion_wait_ns
                        due = t if due is None else min(due, t)
                    wait = tick if due is None else max(
                        0.0, min(tick, (due - self._clock()) / NS))
                    if wait > 0:
                        self._inbox_cond.wait(wait)
                self._bus_kick = False
                batch = list(self._inbox)
                self._inbox.clear()
                self._inbox_imu = self._inbox_frames = 0
                events = list(self._events_in)
                self._events_in.clear()
                drops, self._drop_pending = self._drop_pending, {}
            now = self._clock()
            for ev in events:
                self._write_event(ev)
                self._events += 1
            for source, (count, t0, t1) in drops.items():
                self._record_dropout(source, count, t0, t1, "service inbox full (bus behind)")
            out = self._bus.push_many([(it.t_sample_ns, (source, it), source)
                                       for source, it in batch], now)
            late = bool(out)
            out.extend(self._bus.drain() if stopping else self._bus.release(now))
            if self.fuse:
                self._feed_fusion(batch, now, stopping)
            if late and len(out) > 1:  # late items from push() join the released ones
                out.sort(key=lambda si: si[1].t_sample_ns)
            self._write_released(rec, out)
            if self.fuse:
                self._record_skips(final=stopping and not self._inbox and not len(self._bus))
            with self._lock:
                self.health.progress("bus", now)
            if stopping and not self._inbox and not len(self._bus):
                return

    def _feed_fusion(self, batch: list[tuple[str, Item]], now: int, stopping: bool) -> None:
        """Bus thread: hand the fusion this batch in arrival order (each device's own order;
        the fusion's IMU stage is per node, it needs no order across nodes), except frames:
        a frame waits (in ``_fusion_pending``) until every active IMU source has delivered
        samples within ``fusion_imu_lead_ms`` of its time, or for ``fusion_imu_wait_ms`` after
        it reached the host at the longest; the engine extrapolates each node's orientation
        over what is missing (LiveFusion.orientations_at). Waiting until every IMU passed the
        frame time instead cost a frame ~14 ms here (a 3-sample SAMPLE frame reaches the
        host after its last sample) and more with slower links. The recorder's copy of each
        item still leaves the reorder buffer in time order."""
        feed = self._feeder.put
        pending = self._fusion_pending
        for _, it in batch:
            if isinstance(it, Frame):
                pending.append(it)
            elif not pending or it.t_sample_ns <= pending[0].t_sample_ns:
                feed(it)  # measured before every waiting frame: as in time order
            else:
                # behind the last waiting frame measured before it (the fusion then sees each
                # frame after exactly the samples up to its time that have arrived)
                at = len(pending)
                for i in range(1, len(pending)):
                    if isinstance(pending[i], Frame) and pending[i].t_sample_ns > it.t_sample_ns:
                        at = i
                        break
                pending.insert(at, it)
        if not pending:
            return
        mark = self._bus.watermark_ns(now)
        while pending:
            # the first pending entry is always a frame (IMU samples queue only behind one)
            head = pending[0]
            assert isinstance(head, Frame)
            if not (stopping or mark >= head.t_sample_ns - self._fusion_lead_ns
                    or now - head.t_recv_ns >= self._fusion_wait_ns):
                break
            pending.pop(0)
            if len(self._released_ns) > 256:  # frames the fusion skipped
                self._released_ns.clear()
            self._released_ns[id(head)] = self._clock()
            feed(head)
            while pending and not isinstance(pending[0], Frame):
                feed(pending.pop(0))
        wake = pending[0].t_sample_ns - self._fusion_lead_ns if pending else None
        with self._inbox_cond:
            self._fusion_wake_ns = wake
        if wake is not None:
            # the IMUs behind the frame by more than the lead read what they have now
            self._imu_demand.need(wake)

    def _write_released(self, rec: RecorderLike, out: list[tuple[str, Item]]) -> None:
        """Hand released items to the recorder in their order, counting per source what the
        recorder took without raising. Runs of IMU samples go as one ``write_imus`` batch
        when the recorder has it (one queue entry instead of one per sample)."""
        recorded = self._recorded
        write_imu = rec.write_imu
        write_many: Callable[[list[Item]], Any] | None = getattr(rec, "write_imus", None)
        run: list[Item] = []
        run_sources: dict[str, int] = {}

        def flush() -> None:
            assert write_many is not None
            try:
                write_many(run)
            except Exception as exc:  # noqa: BLE001 - one bad write must not stop recording
                self._write_failed(write_many, exc)
            else:
                for src, n in run_sources.items():
                    recorded[src] = recorded.get(src, 0) + n
            run.clear()
            run_sources.clear()

        for source, it in out:
            is_frame = isinstance(it, Frame)
            if write_many is not None and not is_frame:
                run.append(it)
                run_sources[source] = run_sources.get(source, 0) + 1
                continue
            if run:
                flush()  # the samples before this frame stay before it in the queue
            try:
                if isinstance(it, Frame):
                    # the camera's own JPEG bytes, when it delivered JPEG: not re-encoded
                    if it.jpeg is not None:
                        rec.write_frame(it, it.jpeg)
                    else:
                        rec.write_frame(it)
                else:
                    write_imu(it)
            except Exception as exc:  # noqa: BLE001 - one bad write must not stop recording
                self._write_failed(rec.write_frame if is_frame else write_imu, exc)
            else:
                recorded[source] = recorded.get(source, 0) + 1
        if run:
            flush()

    def _write_failed(self, fn: Callable[..., Any], exc: Exception) -> None:
        key = f"{getattr(fn, '__name__', fn)}:{type(exc).__name__}"
        if key not in self._warned_writes:
            self._warned_writes.add(key)
            log.error("recorder %s failed: %s", getattr(fn, "__name__", fn), exc,
                      exc_info=exc)

    def _safe(self, fn: Callable[..., Any], *args: Any) -> bool:
        try:
            fn(*args)
            return True
        except Exception as exc:  # noqa: BLE001 - one bad write must not stop recording
            self._write_failed(fn, exc)
            return False

    def _record_dropout(self, source: str, count: int, t0: int, t1: int, reason: str) -> None:
        rec = self.parts.recorder
        if self.parts.dropout is not None:
            self._safe(self.parts.dropout, rec, source, count, t0, t1, reason)
        else:
            self._safe(rec.write_event, DriverEvent(source, EventKind.DROPS, self._clock(),
                                                    f"{count} samples lost: {reason}",
                                                    {"count": count, "t_first_ns": t0,
                                                     "t_last_ns": t1, "reason": reason}))

    def _record_skips(self, final: bool = False) -> None:
        """Record the frames (and IMU samples) the fusion skipped as ``fusion`` DROPS events,
        at most one per second (a long stall must not flood /events)."""
        frames, imu = self._feeder.take_skips()
        self._skip_frames.extend(frames)
        self._skip_imu += imu
        now = self._clock()
        if not self._skip_frames and not self._skip_imu:
            return
        if not final and now - self._last_skip_event_ns < NS:
            return
        frames, imu = self._skip_frames, self._skip_imu
        self._skip_frames, self._skip_imu = [], 0
        self._last_skip_event_ns = now
        data: dict[str, Any] = {"frames": len(frames), "imu_samples": imu}
        if frames:
            data["seqs"] = [f.seq for f in frames]
            data["t_sample_ns"] = [f.t_sample_ns for f in frames]
        msg = (f"fusion behind: skipped {len(frames)} frame(s)"
               + (f" between seq {frames[0].seq} and {frames[-1].seq}" if frames else "")
               + (f" and {imu} IMU samples" if imu else "") + " (all recorded)")
        self._safe(self.parts.recorder.write_event,
                   DriverEvent("fusion", EventKind.DROPS, now, msg, data))

    # -- fusion thread -------------------------------------------------------------------------
    def _fusion_loop(self) -> None:
        engine = self.parts.engine
        assert engine is not None
        publish = self.parts.publish
        last_err = 0
        budget = self.cfg.fusion.cpu_budget_pct / 100.0
        while True:
            item = self._feeder.get(0.1)
            now = self._clock()
            with self._lock:
                self.health.progress("fusion", now)
            if self._bus_done.is_set() and (item is None or time.monotonic() > self._tail_until):
                # the bus is flushed and what it fed is fused (or the tail took too long)
                self._note_extrapolation(None, None, now)
                return
            if item is None:
                continue
            try:
                if isinstance(item, Frame):
                    if budget and time.monotonic() < self._next_frame_s:
                        self._feeder.skip(item)  # over the CPU budget: recorded, not fused
                        continue
                    cpu0 = time.thread_time()
                    started = self._clock()
                    released = self._released_ns.pop(id(item), started)
                    self._fusion_busy = True
                    try:
                        result = engine.on_frame(item)
                    finally:
                        self._fusion_busy = False
                        # the engine's own decisions (automatic start, a saved or refused
                        # camera) go to /events even when the step failed
                        drain = getattr(engine, "drain_events", None)
                        for ev in drain() if drain is not None else ():
                            self._safe(self.parts.recorder.write_event, ev)
                    if result is not None and publish is not None:
                        publish(self.parts.recorder, item, result)
                    done = self._clock()
                    if budget:
                        # CPU share <= budget: after a step that took c s of this thread's CPU,
                        # rest c (1/budget - 1) s (a step that blocked without computing, or
                        # waited for the GIL, costs no rest)
                        used = time.thread_time() - cpu0
                        self._next_frame_s = time.monotonic() + used * (1.0 / budget - 1.0)
                    if result is not None:
                        self._note_extrapolation(item, getattr(engine, "last_extrapolation_ns",
                                                               None), done)
                        with self._lock:
                            self._fused += 1
                            self.latencies_ns.append(done - item.t_recv_ns)
                            t0 = item.t_recv_ns
                            self.latency_parts_ns.append((released - t0, started - t0,
                                                          done - t0))
                            self.health.observe("fusion", done)
                else:
                    engine.on_imu(item)
            except Exception as exc:  # noqa: BLE001 - a fusion fault must not stop recording
                with self._lock:
                    self._fusion_errors += 1
                if now - last_err > 5 * NS:  # at most one traceback per 5 s in the journal
                    last_err = now
                    log.error("fusion failed on %s: %s", type(item).__name__, exc,
                              exc_info=True)

    def _note_extrapolation(self, frame: Frame | None, extra: Any, now: int) -> None:
        """Fusion thread: tally how far the engine carried each node's orientation past its
        newest sample for ``frame`` (``extra``: node -> ns, the engine's
        ``last_extrapolation_ns``; engines without it extrapolate nothing) and log it as a
        ``fusion`` INFO event on /events at most once a second: the frames fused with
        extrapolated IMU orientations (their seqs), and per node how often and how far (ms,
        max and mean), so a reviewer sees which poses rest on it (replay, with every sample
        there, interpolates instead). ``frame`` None: write what is tallied now (the end)."""
        st = self._extrap
        if frame is not None:
            st["frames"] += 1
            if isinstance(extra, Mapping) and extra:
                st["seqs"].append(frame.seq)
                for node, ns in extra.items():
                    n, total, top = st["nodes"].get(node, (0, 0, 0))
                    st["nodes"][node] = (n + 1, total + int(ns), max(top, int(ns)))
        if (frame is not None and now - st["t_ns"] < NS) or not st["seqs"]:
            return
        nodes = {node: {"frames": n, "mean_ms": total / n / 1e6, "max_ms": top / 1e6}
                 for node, (n, total, top) in sorted(st["nodes"].items())}
        seqs = list(st["seqs"])
        top_ms = max(v["max_ms"] for v in nodes.values())
        msg = (f"fusion: IMU orientations extrapolated to the frame time on {len(seqs)} of "
               f"{st['frames']} fused frame(s) (at most {top_ms:.1f} ms; the samples just "
               "before those frames arrived after them)")
        self._safe(self.parts.recorder.write_event, DriverEvent(
            "fusion", EventKind.INFO, now, msg,
            {"extrapolated_frames": len(seqs), "fused_frames": st["frames"], "seqs": seqs,
             "nodes": nodes}))
        self.extrapolated_frames += len(seqs)
        self._extrap = self._new_extrap(now)

    @staticmethod
    def _new_extrap(now: int) -> dict[str, Any]:
        return {"t_ns": now, "frames": 0, "seqs": [], "nodes": {}}

    # -- status socket ---------------------------------------------------------------------------
    def _open_status_socket(self) -> None:
        path = Path(self.cfg.service.status_socket)
        s: socket.socket | None = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
            s.bind(str(path))
            # connecting needs write permission: owner and group (operators in group kinefuse)
            os.chmod(path, 0o660)
            s.listen(4)
            s.settimeout(0.2)
        except OSError as exc:
            if s is not None:
                s.close()
            log.warning("status socket %s unavailable (%s); kinefuse status will not work",
                        path, exc)
            return
        self._status_sock = s
        t = threading.Thread(target=self._status_loop, name="status", daemon=True)
        t.start()
        self._threads.append(t)

    def _status_loop(self) -> None:
        s = self._status_sock
        assert s is not None
        while not self._stop.is_set():
            try:
                conn, _ = s.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn:
                with self._lock:
                    body = json.dumps(self._status, default=str).encode() + b"\n"
                with contextlib.suppress(OSError):
                    conn.settimeout(1.0)
                    conn.sendall(body)

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the recorder, then readers, bus, fusion and status threads (returns at once).
        Raises whatever the recorder's start raises (RecorderError: no log directory...)."""
        self.parts.recorder.start()
        self._started_ns = self._clock()
        self._open_status_socket()
        for name, fn in [("bus", self._bus_loop)] + (
                [("fusion", self._fusion_loop)] if self.fuse else []):
            t = threading.Thread(target=fn, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        for r in self.readers.values():
            r.start()
        self._notify(lambda n: n.status(f"starting: opening {len(self.readers)} devices"))
        period = watchdog_period_s()
        if period is not None and abs(period - self.cfg.service.watchdog_s) > 1e-3:
            log.warning("systemd's WatchdogSec is %.1f s but service.watchdog_s is %.1f s; "
                        "keep them equal (the bus is judged stuck after service.watchdog_s)",
                        period, self.cfg.service.watchdog_s)

    def poll(self) -> HealthReport | None:
        """One monitor step: supervise readers; once a second judge health, notify systemd and
        refresh the status snapshot. Returns the new report when one was made."""
        for r in self.readers.values():
            r.supervise()
        now = self._clock()
        if not self._ready and all(r.has_delivered for r in self.readers.values()):
            self._ready = True
            self._notify(lambda n: n.ready(f"recording {len(self.readers)} devices"))
            log.info("all %d devices delivered data: ready", len(self.readers))
        if now - self._last_health_ns < NS:
            return None
        self._last_health_ns = now
        self._trimmer.tick(time.monotonic())
        self._recorder_diagnostics()
        report = self._evaluate(now)
        if report.ok and self._ready:
            self._notify(lambda n: n.watchdog())
        self._notify(lambda n: n.status(report.summary()))
        # Log a check when it turns bad and when it recovers, not every second while it stays
        # bad (its message carries changing numbers; STATUS= and kinefuse status show those).
        failing = {c.name: c.message for c in report.checks if not c.ok}
        for name, msg in failing.items():
            if name not in self._warned:
                log.warning("health: %s", msg)
        for name in self._warned - failing.keys():
            log.info("health: %s is fine again", name)
        self._warned = set(failing)
        return report

    def _recorder_diagnostics(self) -> None:
        poll = getattr(self.parts.recorder, "poll_diagnostics", None)
        if poll is None:
            return
        try:
            diags = poll()
        except Exception as exc:  # noqa: BLE001 - diagnostics are best effort
            log.warning("recorder diagnostics unavailable: %s", exc)
            return
        for d in diags:
            level = {"error": logging.ERROR, "warning": logging.WARNING}.get(d.level, logging.INFO)
            log.log(level, "recorder [%s] %s", d.code, d.message)

    def _recorder_status(self) -> dict[str, Any]:
        st = getattr(self.parts.recorder, "status", None)
        if st is None:
            return {}
        try:
            s = st()
        except Exception:  # noqa: BLE001 - status is best effort
            return {}
        return {"running": s.running, "level": s.level,
                "segment": str(s.segment) if s.segment else None,
                "finished_segments": len(s.finished_segments), "queue_depth": s.queue_depth,
                "dropped": s.dropped, "written": s.written}

    def _notify(self, fn: Callable[[Notifier], Any]) -> None:
        try:
            fn(self.parts.notifier)
        except OSError as exc:
            log.warning("sd_notify failed: %s", exc)

    def _evaluate(self, now: int) -> HealthReport:
        cpu = time.process_time()
        if self._cpu_last is not None:
            dt = (now - self._cpu_last[1]) / NS
            pct = 100.0 * (cpu - self._cpu_last[0]) / dt if dt > 0 else 0.0
        else:
            pct = 0.0
        self._cpu_last = (cpu, now)
        free_mb = float("inf")
        with contextlib.suppress(OSError):
            free_mb = shutil.disk_usage(self.cfg.recorder.dir).free / 1e6
        rec = self._recorder_status()
        with self._lock:
            self.health.observe_cpu(pct)
            self.health.observe_disk(free_mb)
            if rec:
                level = rec["level"]
                self.health.observe_condition("recorder:level", level == "all",
                                              f"recorder degraded to {level!r} (disk full)")
                self.health.observe_condition("recorder:thread", rec["running"],
                                              "recorder writer thread is not running",
                                              critical=True)
            report = self.health.evaluate(now)
            self._report = report
            self._status = self._snapshot(report, rec)
        return report

    def _snapshot(self, report: HealthReport, rec: dict[str, Any]) -> dict[str, Any]:
        lat = np.asarray(self.latencies_ns, dtype=np.float64)[-500:] / 1e6
        c = self.counters_unlocked()
        return {
            "state": ("stopping" if self._stop.is_set()
                      else "ready" if self._ready else "starting"),
            "pid": os.getpid(),
            "device": self.cfg.device.name,
            "uptime_s": (report.t_ns - self._started_ns) / NS,
            "ok": report.ok,
            "healthy": report.healthy,
            "summary": report.summary(),
            "warnings": list(report.warnings),
            "fusion": self.fuse,
            "recorder_dir": str(self.cfg.recorder.dir),
            "sources": [asdict(s) for s in report.sources],
            "readers": [asdict(r.stats()) for r in self.readers.values()],
            "counters": asdict(c),
            "recorder": rec,
            "latency_ms": ({"p50": float(np.percentile(lat, 50)),
                            "p99": float(np.percentile(lat, 99))} if lat.size else {}),
        }

    def counters_unlocked(self) -> ServiceCounters:
        return ServiceCounters(dict(self._received), dict(self._recorded), dict(self._dropped),
                               self._fused, self._feeder.skipped_frames,
                               self._feeder.skipped_imu, self._fusion_errors,
                               self._bus.stats().late, self._events)

    def counters(self) -> ServiceCounters:
        with self._lock:
            return self.counters_unlocked()

    @property
    def ready(self) -> bool:
        return self._ready

    def status(self) -> dict[str, Any]:
        with self._lock:
            return dict(self._status)

    def request_stop(self) -> None:
        """Thread- and signal-safe: make :meth:`run` return after a clean shutdown."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Stop readers, flush the bus into the recorder, stop fusion, finish the segment."""
        self._stop.set()
        self._notify(lambda n: n.stopping("stopping: finishing the active log segment"))
        for r in self.readers.values():
            r.stop()
        self._imu_demand.release()  # no coalescing waits while stopping
        for r in self.readers.values():
            if not r.join(timeout_s):
                log.warning("reader %s did not stop within %.0f s", r.name, timeout_s)
        with self._inbox_cond:
            self._drain.set()
            self._inbox_cond.notify_all()
        for t in self._threads:
            if t.name == "fusion":
                continue
            t.join(timeout_s)
            if t.is_alive():
                log.warning("thread %s did not stop within %.0f s", t.name, timeout_s)
        # Let the fusion finish what the bus fed it (bounded: a stalled fusion must not hold up
        # the end of the recording).
        self._tail_until = time.monotonic() + min(3.0, timeout_s)
        self._bus_done.set()
        for t in self._threads:
            if t.name == "fusion":
                t.join(timeout_s)
                if t.is_alive():
                    log.warning("fusion did not stop within %.0f s", timeout_s)
        try:
            self.parts.recorder.stop()
        finally:
            if self._status_sock is not None:
                self._status_sock.close()
                with contextlib.suppress(OSError):
                    Path(self.cfg.service.status_socket).unlink()
            self.parts.notifier.close()

    def run(self, *, duration_s: float | None = None, handle_signals: bool = True) -> int:
        """Start, monitor until stopped (signal, :meth:`request_stop` or ``duration_s``), shut
        down cleanly. Returns 0."""
        previous: dict[signal.Signals, Any] = {}
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                previous[sig] = signal.signal(sig, lambda *_: self._stop.set())
        try:
            self.start()
            deadline = None if duration_s is None else time.monotonic() + duration_s
            while not self._stop.wait(0.1):
                self.poll()
                if deadline is not None and time.monotonic() >= deadline:
                    break
        finally:
            self.shutdown()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return 0


def clock_residual_ns(ev: DriverEvent) -> float | None:
    """The clock-fit residual (ns) a CLOCK_FIT event carries (``fit.residual_rms_ns`` of the
    serial driver, or a flat ``residual_ns``), None when it has none."""
    fit = ev.data.get("fit")
    value = fit.get("residual_rms_ns") if isinstance(fit, Mapping) else None
    if value is None:
        value = ev.data.get("residual_ns")
    return float(value) if isinstance(value, (int, float)) else None


def status_from_socket(path: str | os.PathLike[str], timeout_s: float = 2.0) -> Mapping[str, Any]:
    """Ask a running service for its status. Raises OSError when none answers."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(os.fspath(path))
        chunks = []
        while True:
            b = s.recv(65536)
            if not b:
                break
            chunks.append(b)
    data: Mapping[str, Any] = json.loads(b"".join(chunks))
    return data
