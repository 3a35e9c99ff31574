"""One reader thread per device, supervised: a thread that dies is logged and restarted with
exponential backoff, while every other device goes on being read.

A reader thread opens its driver (``drivers.registry`` URI backends, :mod:`drivers.base`
protocol), loops on ``read(timeout)``, hands what arrived to ``deliver`` and the driver's events
to ``on_event``. Any exception (the device unplugged, a read error, a bug) ends the thread after
closing the driver; :meth:`DeviceReader.supervise`, called periodically by the service, notices
and starts a fresh thread after the backoff. That one code path covers an unplugged serial node
(open fails with DeviceNotFound until it is back), a rebooted node and a camera that vanished.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers.base import Driver
from drivers.errors import DriverError
from edge.types import DriverEvent, EventKind, Frame, ImuSample

Item = ImuSample | Frame
#: how often the reader of a driver that delivers through a sink looks at it (s): events
#: (clock fits, status) wait at most this long for the bus; a bare wake-up costs ~50 us here
_SINK_IDLE_S = 0.25


@dataclass(frozen=True, slots=True)
class Backoff:
    """Restart delays: ``initial_s`` doubling to ``max_s``; reset once a thread has run for
    ``healthy_s`` (a node that comes back and stays up is retried fast the next time)."""

    initial_s: float = 0.2
    max_s: float = 5.0
    factor: float = 2.0
    healthy_s: float = 10.0

    def delay_s(self, failures: int) -> float:
        """Delay before restart number ``failures`` (1-based), s."""
        return float(min(self.max_s, self.initial_s * self.factor ** max(0, failures - 1)))


class ImuDemand:
    """How recent the IMU samples must be that the consumer needs now, shared by the service
    (one writer: the bus) and the IMU readers and drivers (waiters). Thread-safe.

    The bus holds a camera frame until every IMU has delivered samples at least as recent (its
    watermark); :meth:`need` says so with the frame's sample time. An IMU reader or serial
    driver that has delivered samples up to ``have_ns`` calls :meth:`wait` to coalesce: it
    returns at once when samples newer than ``have_ns`` are needed, else when a newer need
    comes, else after the timeout. So a wake-up handles several SAMPLE frames (most of a
    reader's CPU is per wake-up) while no frame waits longer for the IMUs than without it.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._until_ns = -(1 << 62)
        self._open = True

    @property
    def until_ns(self) -> int:
        return self._until_ns

    def need(self, t_ns: int) -> None:
        """Samples up to ``t_ns`` (host ns, sample time) are needed now."""
        with self._cond:
            if t_ns > self._until_ns:
                self._until_ns = int(t_ns)
                self._cond.notify_all()

    def release(self) -> None:
        """From now on nobody waits (shutdown: drain promptly)."""
        with self._cond:
            self._open = False
            self._cond.notify_all()

    def wait(self, have_ns: int, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` unless samples newer than ``have_ns`` are needed; True when
        they are (returned early or at once)."""
        with self._cond:
            if not self._open or self._until_ns > have_ns:
                return True
            deadline = time.monotonic() + timeout_s
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
                if not self._open or self._until_ns > have_ns:
                    return True


@dataclass(frozen=True, slots=True)
class ReaderStats:
    name: str
    uri: str
    alive: bool
    opened: bool  # the current thread's driver is open
    received: int  # samples (IMU) or frames (camera) handed to the service
    starts: int
    failures: int
    last_error: str
    info: str


class DeviceReader:
    """Reads one device. ``factory()`` builds an unopened driver; ``deliver(name, items)`` and
    ``on_event(event)`` are called from the reader thread and must not block for long;
    ``after_deliver(items)`` (optional) right after each delivery, in the reader thread (work
    that may take a while but should not hold up the delivery). ``demand`` and ``coalesce_s``:
    see :class:`ImuDemand`."""

    def __init__(self, name: str, uri: str, factory: Callable[[], Driver[Any]],
                 deliver: Callable[[str, list[Item]], None],
                 on_event: Callable[[DriverEvent], None], *, log: logging.Logger,
                 backoff: Backoff = Backoff(), read_timeout_s: float = 0.1,
                 clock_ns: Callable[[], int] = time.monotonic_ns,
                 demand: ImuDemand | None = None, coalesce_s: float = 0.0,
                 after_deliver: Callable[[list[Item]], None] | None = None) -> None:
        self.name = name
        self.uri = uri
        self._factory = factory
        self._deliver = deliver
        self._on_event = on_event
        self._log = log
        self._backoff = backoff
        self._timeout = read_timeout_s
        self._clock = clock_ns
        # Coalescing: after delivering IMU samples, wait up to coalesce_s for more unless newer
        # ones are needed (ImuDemand: a frame waits for the IMUs); a driver that can coalesce
        # its own reads (set_demand) is handed the same demand.
        self._demand = demand
        self._coalesce = coalesce_s if demand is not None else 0.0
        self._after_deliver = after_deliver  # called in this thread after each delivery
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._opened = False
        self._ever_delivered = threading.Event()
        self._received = 0
        self._starts = 0
        self._failures = 0  # consecutive
        self._total_failures = 0
        self._last_error = ""
        self._info = uri
        self._thread_started_ns = 0
        self._restart_at_ns: int | None = None

    # -- control (service thread) --------------------------------------------------------------
    def start(self) -> None:
        if self._stop.is_set():
            return
        self._starts += 1
        self._thread_started_ns = self._clock()
        self._thread = threading.Thread(target=self._run, name=f"reader-{self.name}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Ask the thread to finish; :meth:`join` waits for it."""
        self._stop.set()

    def join(self, timeout_s: float) -> bool:
        t = self._thread
        if t is not None:
            t.join(timeout_s)
            return not t.is_alive()
        return True

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def has_delivered(self) -> bool:
        """At least one sample/frame arrived since start (for READY=1)."""
        return self._ever_delivered.is_set()

    def supervise(self) -> float | None:
        """Restart a dead thread when its backoff has passed. Returns the seconds until the
        pending restart (None when the thread is alive or stopping)."""
        if self._stop.is_set() or self.alive:
            return None
        now = self._clock()
        if self._restart_at_ns is None:
            ran_s = (now - self._thread_started_ns) / 1e9
            if ran_s >= self._backoff.healthy_s:
                self._failures = 0
            self._failures += 1
            self._total_failures += 1
            delay = self._backoff.delay_s(self._failures)
            self._restart_at_ns = now + int(delay * 1e9)
            self._log.log(logging.WARNING if self._failures <= 3 else logging.DEBUG,
                          "reader %s stopped (%s); restarting in %.1f s (attempt %d)",
                          self.name, self._last_error or "no error", delay, self._failures)
        if now >= self._restart_at_ns:
            self._restart_at_ns = None
            self.start()
            return None
        return (self._restart_at_ns - now) / 1e9

    def stats(self) -> ReaderStats:
        with self._lock:
            return ReaderStats(self.name, self.uri, self.alive, self._opened, self._received,
                               self._starts, self._total_failures, self._last_error, self._info)

    # -- the thread ------------------------------------------------------------------------------
    def _sink(self, items: list[Item]) -> None:
        """Deliver from a driver's own thread (drivers with ``set_sink``)."""
        self._received += len(items)  # only the driver's one thread calls this
        if not self._ever_delivered.is_set():
            self._ever_delivered.set()
        self._deliver(self.name, items)

    def _run(self) -> None:
        driver: Driver[Any] | None = None
        try:
            driver = self._factory()
            driver.open()
            with self._lock:
                self._opened = True
                self._info = driver.info
            self._log.info("reader %s: opened %s", self.name, driver.info)
            set_demand = getattr(driver, "set_demand", None)
            if self._coalesce > 0 and callable(set_demand):
                set_demand(self._demand, self._coalesce)
            set_sink = getattr(driver, "set_sink", None)
            sinking = callable(set_sink)
            if set_sink is not None and sinking:
                # the driver's thread delivers itself: no wake-up of this thread per frame
                # (which then only looks for a fatal error, a sink fallback's queue and the
                # events, _SINK_IDLE_S apart, and stops at once when asked)
                set_sink(self._sink)
            next_events = 0.0
            coalesce, demand = self._coalesce, self._demand
            while not self._stop.is_set():
                if sinking and self._stop.wait(_SINK_IDLE_S):
                    break
                got = driver.read(0.0 if sinking else self._timeout)
                items: list[Item]
                if got is None:
                    items = []
                elif isinstance(got, list):
                    items = got
                else:
                    items = [got]
                if items:
                    self._received += len(items)  # only this thread writes it
                    if not self._ever_delivered.is_set():
                        self._ever_delivered.set()
                    self._deliver(self.name, items)
                    if self._after_deliver is not None:
                        self._after_deliver(items)
                    last = items[-1]
                    if coalesce > 0 and demand is not None and not isinstance(last, Frame):
                        # more samples per delivery, unless newer ones are needed now
                        demand.wait(last.t_sample_ns, coalesce)
                # events are rare: look every 50 ms, not after each of the ~75 reads a second
                now_s = time.monotonic()
                if now_s >= next_events or not items:
                    next_events = now_s + 0.05
                    for ev in driver.poll_events():
                        self._on_event(ev)
        except Exception as exc:  # noqa: BLE001 - any failure restarts this reader only
            with self._lock:
                repeat = self._last_error == f"{type(exc).__name__}: {exc}"
                self._last_error = f"{type(exc).__name__}: {exc}"
            if isinstance(exc, DriverError):
                # the device's own words are the message (an unplugged device is not a bug);
                # the same failure again while it stays away is only worth a debug line
                self._log.log(logging.DEBUG if repeat else logging.ERROR,
                              "reader %s failed: %s", self.name, self._last_error)
            else:
                self._log.error("reader %s failed: %s\n%s", self.name, self._last_error,
                                traceback.format_exc(limit=6))
            self._on_event(DriverEvent(self.name, EventKind.ERROR, self._clock(),
                                       f"reader failed: {self._last_error}",
                                       {"uri": self.uri}))
        finally:
            with self._lock:
                self._opened = False
            if driver is not None:
                try:
                    for ev in driver.poll_events():
                        self._on_event(ev)
                    driver.close()
                except Exception as exc:  # noqa: BLE001 - closing a broken device may fail too
                    self._log.warning("reader %s: close failed: %s", self.name, exc)
