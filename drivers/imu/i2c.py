"""``imu+i2c://BUS/0xADDR?model=icm20948&mux=0x70&channel=3#left_forearm``: a 9-axis IMU on a
Linux I2C bus (smbus2), optionally behind a TCA9548A.

URI parts
    ``BUS``        the /dev/i2c-BUS number (the parent bus when a mux is named)
    ``0xADDR``     the chip's 7-bit address (ICM-20948: 0x68/0x69; LSM6DSO: 0x6A/0x6B)
    ``model``      ``icm20948`` (default) or ``lsm6dso`` (LSM6DSO + LIS3MDL, ``mag=0x1c``)
    ``mux``        TCA9548A address (0x70..0x77) and ``channel`` 0..7; ``muxmode`` auto|kernel|user
                   (see :mod:`drivers.imu.mux`)
    ``odr``        Hz (ICM-20948: nearest 1125/(1+div); LSM6DSO: 104/208/416...), default 225/208
    ``acc_fs``     g, ``gyro_fs`` dps (defaults 8 and 2000)
    ``stamp``      ``fit`` (default) or ``read``: how records are timed (below)
    ``poll_ms``    how often the FIFO is drained (default 20 ms: ~5 records of 23 bytes, one
                   ``i2c_rdwr`` per chip). Five chips at 225 Hz load a 400 kHz bus to 67 %
                   (counted in SCL clocks on the emulated bus, tests/drivers/test_icm20948.py);
                   run the bus at 400 kHz (``dtparam=i2c_arm_baudrate=400000``), 100 kHz is
                   too slow for five.
    ``#fragment``  the node name carried by every sample (default ``i2c1-0x68-ch3``)

Timestamps (``t_sample_ns``)
    The chips' FIFOs carry no time, so records are stamped from the host clock. Around each
    drain the driver notes ``t_read`` (``time.monotonic_ns()`` just before the FIFO count is
    read; the count is latched by that read) and ``t_done`` (just after the count came back). Record
    ``i`` of the ``n`` counted (0 = oldest) then gets

    * ``stamp=read``: ``t_read - (n - 1 - i) / ODR``, the host time of the FIFO read minus the
      record's index from the newest over the ODR. The newest record was measured between one
      period and zero before ``t_read``, so these stamps are late by half a period on average
      (2.2 ms at 225 Hz) and jitter uniformly over one period (RMS P/sqrt(12) = 1.3 ms);
    * ``stamp=fit`` (default): the same reads, combined. Every drain bounds the chip's sample
      clock ``t(k) = a + b k`` (record k = newest was complete before ``t_done``, record k + 1
      was not yet there at ``t_read``); :class:`FifoClock` takes ``b`` (the chip's true rate,
      off nominal by up to a percent) from the tightest bounds of each eighth of the last ~10 s
      (from 0.5 s on; late reads only loosen bounds) and ``a`` from the tightest of all (the
      minimum-delay envelope, as :mod:`edge.clock` does for the serial nodes; its general fit
      costs 2 ms, too slow for 250 drains/s, this one ~50 us).
      Until 8 drains are in, it falls back to ``stamp=read``. Measured on the emulator with
      0..3 ms late wake-ups plus 60 ms stalls 2 % of the time, chip clock 0 or 4000 ppm off:
      RMS error 0.06 / 0.19 ms (max 0.18 / 0.50 ms) against 2.7 / 2.4 ms for ``stamp=read``
      (tests/drivers/test_icm20948.py prints them).

    ``t_device_us`` is the record counter times the nominal period (a synthetic device clock,
    since the chip has none), wrapping at 2**32 like a node's u32 microsecond clock.

The bus is injected: ``bus_factory(n)`` returns an ``smbus2.SMBus``-like object for /dev/i2c-n
(default: ``smbus2.SMBus``); the chip drivers get a :class:`SmbusPort` and never open a bus.
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol
from urllib.parse import parse_qs, urlsplit

import numpy as np
from smbus2 import i2c_msg

from drivers.base import ImuDriver
from drivers.errors import DeviceNotFound, DriverError
from drivers.imu import icm20948 as icm
from drivers.imu.mux import (
    UserSpaceMux,
    bus_lock,
    check_channel,
    check_mux_address,
    kernel_channel_bus,
)
from edge.types import DriverEvent, EventKind, ImuSample, ImuScales

SMBUS_BLOCK_MAX = 32
MODELS = ("icm20948", "lsm6dso")
RECONNECT_BACKOFF_S = (0.5, 1.0, 2.0, 5.0)


class ChipDriver(Protocol):
    """What :class:`I2cImuDriver` needs from a chip driver."""

    chip: str
    #: On FIFO overflow the chip keeps the oldest data (snapshot) rather than the newest.
    overflow_keeps_oldest: bool

    def probe(self) -> int: ...

    def init(self) -> ImuScales: ...

    def read_fifo(self, max_records: int | None = None,
                  mark: Callable[[], int] | None = None) -> icm.FifoBatch: ...

    def close(self) -> None: ...


def default_bus_factory(number: int) -> Any:
    """Open /dev/i2c-``number`` with smbus2 (raises DeviceNotFound when it does not exist)."""
    from smbus2 import SMBus

    try:
        return SMBus(number)
    except (FileNotFoundError, PermissionError, OSError) as exc:
        hint = ("; is I2C enabled (raspi-config / dtparam=i2c_arm=on) and is the user in the "
                "i2c group?")
        raise DeviceNotFound(f"cannot open /dev/i2c-{number}: {exc}{hint}") from exc


#: What opens a bus when no factory is passed; tests replace it to run against the emulator.
DEFAULT_BUS_FACTORY: Callable[[int], Any] = default_bus_factory


class FifoClock:
    """Host time of FIFO record ``k`` from drain times (pure: times are passed in).

    Each :meth:`add` says: record ``k`` was in the FIFO by ``t_done_ns`` and record ``k + 1``
    was not yet there at ``t_read_ns``. The model ``t(k) = a + b k`` takes ``b`` from least
    squares over the window (nominal while the window spans < ``min_span_s``), clamped to
    +-``max_rate_error`` of nominal, and ``a`` midway between the tightest bounds (slightly
    contradictory bounds, from a slope still settling, still give their midpoint); bounds
    contradictory by several periods (a clock jump) restart the window.
    """

    def __init__(self, nominal_period_ns: float, *, window: int = 512, min_points: int = 8,
                 min_span_s: float = 0.5, max_rate_error: float = 0.03) -> None:
        self.nominal = float(nominal_period_ns)
        self.window = window
        self.min_points = min_points
        self.min_span_s = min_span_s
        self.max_rate_error = max_rate_error
        self.k: deque[int] = deque(maxlen=window)
        self.t1: deque[int] = deque(maxlen=window)
        self.t4: deque[int] = deque(maxlen=window)
        self.a: float | None = None
        self.b = self.nominal
        self.k0 = 0
        self.restarts = 0

    def reset(self) -> None:
        self.k.clear()
        self.t1.clear()
        self.t4.clear()
        self.a = None
        self.b = self.nominal

    def add(self, k_newest: int, t_read_ns: int, t_done_ns: int) -> None:
        self.k.append(k_newest)
        self.t1.append(t_read_ns)
        self.t4.append(t_done_ns)
        if len(self.k) < self.min_points:
            self.a = None
            return
        self.k0 = self.k[0]
        y0 = self.t1[0]
        k = np.asarray(self.k, dtype=np.float64) - self.k0
        t1 = np.asarray(self.t1, dtype=np.float64) - y0
        t4 = np.asarray(self.t4, dtype=np.float64) - y0
        b = self.nominal
        if (k[-1] - k[0]) * self.nominal >= self.min_span_s * 1e9:
            b = self._slope(k, t1, t4)
            lim = self.nominal * self.max_rate_error
            b = min(max(b, self.nominal - lim), self.nominal + lim)
        lo = float(np.max(t1 - b * (k + 1)))  # record k + 1 came after t_read
        hi = float(np.min(t4 - b * k))  # record k was there by t_done
        if lo > hi + 4 * b:  # contradictory by several periods: the chip's clock jumped
            self.restarts += 1
            last = (self.k[-1], self.t1[-1], self.t4[-1])
            self.reset()
            self.add(*last)
            return
        self.b = b
        self.a = y0 + (lo + hi) / 2.0

    def _slope(self, k: np.ndarray, t1: np.ndarray, t4: np.ndarray, segments: int = 8) -> float:
        """The rate from the tightest bounds of each of ``segments`` stretches of the window:
        late reads (a starved thread) only loosen bounds, so the tightest ones are the honest
        ones, and a least-squares fit through them (one slope, an intercept for the upper and
        one for the lower bounds) is not pulled by the late reads as a fit to all would be."""
        b0 = self.nominal
        edges = np.linspace(k[0], k[-1], segments + 1)
        seg = np.clip(np.searchsorted(edges, k, side="right") - 1, 0, segments - 1)
        up = t4 - b0 * k
        low = t1 - b0 * (k + 1)
        xs_u, ys_u, xs_l, ys_l = [], [], [], []
        for s_ in range(segments):
            idx = np.flatnonzero(seg == s_)
            if idx.size == 0:
                continue
            j = idx[np.argmin(up[idx])]
            xs_u.append(k[j])
            ys_u.append(t4[j])
            j = idx[np.argmax(low[idx])]
            xs_l.append(k[j] + 1)
            ys_l.append(t1[j])
        xu, yu, xl, yl = (np.asarray(v) for v in (xs_u, ys_u, xs_l, ys_l))
        dxu, dxl = xu - xu.mean(), xl - xl.mean()
        den = float(np.dot(dxu, dxu) + np.dot(dxl, dxl))
        if den <= 0:
            return b0
        return float((np.dot(dxu, yu - yu.mean()) + np.dot(dxl, yl - yl.mean())) / den)

    def times(self, k: np.ndarray) -> np.ndarray | None:
        """Host ns of records ``k`` (int64), or None until enough drains were seen."""
        if self.a is None:
            return None
        return np.rint(self.a + self.b * (np.asarray(k, dtype=np.float64) - self.k0)).astype(
            np.int64)


class SmbusPort:
    """A :class:`drivers.imu.registers.RegisterPort` over an smbus2-like bus.

    Blocks above 32 bytes (the SMBus limit) go as one combined write-register/read transfer
    through ``i2c_rdwr``. With a user-space mux, the outermost ``transaction()`` selects the
    channel, under the bus's process-wide lock.
    """

    def __init__(self, bus: Any, addr: int, *, where: str, lock_id: str,
                 mux: UserSpaceMux | None = None, channel: int | None = None) -> None:
        self.bus = bus
        self.addr = addr
        self.where = where
        self._lock = bus_lock(lock_id)
        self._mux = mux
        self._channel = channel
        self._depth = 0

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        with self._lock:
            if self._depth == 0 and self._mux is not None and self._channel is not None:
                self._mux.select(self._channel)
            self._depth += 1
            try:
                yield
            finally:
                self._depth -= 1

    def read_byte(self, reg: int) -> int:
        with self.transaction():
            value: int = self.bus.read_byte_data(self.addr, reg)
            return value

    def write_byte(self, reg: int, value: int) -> None:
        with self.transaction():
            self.bus.write_byte_data(self.addr, reg, value)

    def read_block(self, reg: int, length: int) -> bytes:
        if length <= 0:
            return b""
        with self.transaction():
            if length <= SMBUS_BLOCK_MAX:
                return bytes(self.bus.read_i2c_block_data(self.addr, reg, length))
            wr = i2c_msg.write(self.addr, [reg])
            rd = i2c_msg.read(self.addr, length)
            self.bus.i2c_rdwr(wr, rd)
            return bytes(rd)


@dataclass(frozen=True, slots=True)
class I2cUri:
    """A parsed ``imu+i2c://`` URI (see the module docstring); raises DriverError when bad."""

    bus: int
    addr: int
    model: str = "icm20948"
    mux: int | None = None
    channel: int | None = None
    muxmode: str = "auto"
    odr_hz: float | None = None
    acc_fs_g: float = 8.0
    gyro_fs_dps: float = 2000.0
    poll_ms: float = 20.0
    mag_addr: int | None = None
    node: str = ""
    stamp: str = "fit"

    @staticmethod
    def parse(uri: str) -> I2cUri:
        parts = urlsplit(uri)
        if parts.scheme.lower() != "imu+i2c":
            raise DriverError(f"{uri!r}: not an imu+i2c:// URI")
        try:
            bus = int(parts.netloc)
        except ValueError:
            raise DriverError(f"{uri!r}: the bus must be a number (imu+i2c://1/0x68)") from None
        try:
            addr = int(parts.path.strip("/"), 0)
        except ValueError:
            raise DriverError(
                f"{uri!r}: the address must be like 0x68 (imu+i2c://1/0x68)") from None
        q = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
        known = {"model", "mux", "channel", "muxmode", "odr", "acc_fs", "gyro_fs", "poll_ms",
                 "mag", "node", "stamp"}
        unknown = sorted(set(q) - known)
        if unknown:
            raise DriverError(f"{uri!r}: unknown option(s) {', '.join(unknown)}; "
                              f"known: {', '.join(sorted(known))}")
        model = q.get("model", "icm20948").lower()
        if model not in MODELS:
            raise DriverError(f"{uri!r}: model {model!r} unknown; known: {', '.join(MODELS)}")
        if not 0x03 <= addr <= 0x77:
            raise DriverError(f"{uri!r}: {addr:#04x} is not a 7-bit I2C address")

        def num(key: str, conv: Callable[[str], Any]) -> Any:
            if key not in q:
                return None
            try:
                return conv(q[key])
            except ValueError:
                raise DriverError(f"{uri!r}: {key}={q[key]!r} is not a number") from None

        mux = num("mux", lambda s: int(s, 0))
        channel = num("channel", int)
        if mux is not None:
            check_mux_address(mux)
            if channel is None:
                raise DriverError(f"{uri!r}: mux= needs channel=0..7")
            check_channel(channel)
        elif channel is not None:
            raise DriverError(f"{uri!r}: channel= needs mux=0x70 (the multiplexer's address)")
        muxmode = q.get("muxmode", "auto")
        if muxmode not in ("auto", "kernel", "user"):
            raise DriverError(f"{uri!r}: muxmode={muxmode!r}; accepted: auto, kernel, user")
        node = parts.fragment or q.get("node", "") or (
            f"i2c{bus}-{addr:#04x}" + (f"-ch{channel}" if channel is not None else ""))
        stamp = q.get("stamp", "fit")
        if stamp not in ("fit", "read"):
            raise DriverError(f"{uri!r}: stamp={stamp!r}; accepted: fit, read")
        poll = num("poll_ms", float)
        if poll is not None and not 1.0 <= poll <= 1000.0:
            raise DriverError(f"{uri!r}: poll_ms={poll:g} outside 1..1000")
        return I2cUri(
            bus=bus, addr=addr, model=model, mux=mux, channel=channel, muxmode=muxmode,
            odr_hz=num("odr", float), acc_fs_g=num("acc_fs", float) or 8.0,
            gyro_fs_dps=num("gyro_fs", float) or 2000.0, poll_ms=poll or 20.0,
            mag_addr=num("mag", lambda s: int(s, 0)), node=node, stamp=stamp,
        )

    @property
    def where(self) -> str:
        s = f"I2C bus {self.bus} address {self.addr:#04x}"
        if self.mux is not None:
            s += f" (TCA9548A {self.mux:#04x} channel {self.channel})"
        return s


def make_chip(u: I2cUri, port: SmbusPort, sleep: Callable[[float], None],
              clock: Callable[[], float]) -> ChipDriver:
    if u.model == "icm20948":
        div = icm.divider_for(u.odr_hz) if u.odr_hz else 4
        cfg = icm.Icm20948Config(acc_fs_g=u.acc_fs_g, gyro_fs_dps=u.gyro_fs_dps, divider=div)
        return icm.Icm20948(port, cfg, sleep=sleep, clock=clock)
    from drivers.imu import lsm6dso

    mag_port = None
    mag_addr = u.mag_addr if u.mag_addr is not None else lsm6dso.LIS3MDL_ADDRESSES[0]
    mag_port = SmbusPort(port.bus, mag_addr, where=port.where.replace(
        f"address {u.addr:#04x}", f"address {mag_addr:#04x}"), lock_id=str(u.bus),
        mux=port._mux, channel=port._channel)
    lcfg = lsm6dso.Lsm6dsoConfig(acc_fs_g=u.acc_fs_g, gyro_fs_dps=u.gyro_fs_dps,
                                 odr_hz=u.odr_hz or 208.0)
    return lsm6dso.Lsm6dsoLis3mdl(port, mag_port, lcfg, sleep=sleep)


class I2cImuDriver(ImuDriver):
    """ImuDriver for ``imu+i2c://`` (see the module docstring).

    ``read(timeout)`` waits for the next poll time (at most ``timeout`` s), drains the FIFO and
    returns the records as :class:`edge.types.ImuSample` with raw counts and SI values. A bus
    failure emits DISCONNECTED and the driver re-initialises the chip with back-off (0.5, 1, 2,
    5 s); ``read`` returns [] meanwhile. ``open()`` raises DeviceNotFound / DeviceMismatch /
    DriverError naming bus, address, value read and expected.
    """

    schemes = ("imu+i2c",)

    def __init__(
        self,
        uri: str,
        *,
        bus_factory: Callable[[int], Any] | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
        sysfs_root: str = "/sys",
    ) -> None:
        super().__init__(uri)
        self.cfg = I2cUri.parse(uri)
        self._factory = bus_factory
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._sysfs = sysfs_root
        self._bus: Any = None
        self._chip: ChipDriver | None = None
        self.scales: ImuScales | None = None
        self._seq = 0
        self._next_poll_ns = 0
        self._last_t_ns: int | None = None
        self._after_overflow = False
        self._failures = 0
        self._retry_at_ns = 0
        self.bus_number = self.cfg.bus
        self.mux_mode = "none"

    @property
    def info(self) -> str:
        chip = self._chip.chip if self._chip else self.cfg.model
        extra = ""
        if self.scales:
            s = self.scales
            extra = (f", {s.odr_hz:.1f} Hz, +-{s.acc_fs_g:g} g, +-{s.gyro_fs_dps:g} dps")
        return f"{chip} {self.cfg.node} on {self.cfg.where} via {self.mux_mode} mux{extra}"

    # -- opening
    def _open_bus(self) -> tuple[Any, UserSpaceMux | None, str]:
        u = self.cfg
        factory = self._factory or DEFAULT_BUS_FACTORY
        if u.mux is None:
            self.mux_mode = "no"
            return factory(u.bus), None, str(u.bus)
        assert u.channel is not None
        kbus = None
        if u.muxmode in ("auto", "kernel"):
            kbus = kernel_channel_bus(u.bus, u.mux, u.channel, self._sysfs)
            if kbus is None and u.muxmode == "kernel":
                raise DeviceNotFound(
                    f"muxmode=kernel but no kernel i2c-mux is bound at {u.mux:#04x} on bus "
                    f"{u.bus} (no {self._sysfs}/bus/i2c/devices/{u.bus}-{u.mux:04x}/channel-"
                    f"{u.channel}); add dtoverlay=i2c-mux,pca9548,addr={u.mux:#04x} or use "
                    f"muxmode=user"
                )
        if kbus is not None:
            self.mux_mode = f"kernel (/dev/i2c-{kbus})"
            self.bus_number = kbus
            return factory(kbus), None, str(kbus)
        self.mux_mode = "user-space"
        bus = factory(u.bus)
        mux = UserSpaceMux(bus, u.mux, where=f"I2C bus {u.bus} address {u.mux:#04x}")
        return bus, mux, str(u.bus)

    def _open(self) -> None:
        self._bus, mux, lock_id = self._open_bus()
        self._mux, self._lock_id = mux, lock_id
        try:
            self._init_chip(mux, lock_id)
        except BaseException:
            self._close_bus()
            raise

    def _init_chip(self, mux: UserSpaceMux | None, lock_id: str) -> None:
        port = SmbusPort(self._bus, self.cfg.addr, where=self.cfg.where, lock_id=lock_id,
                         mux=mux, channel=self.cfg.channel)
        self._chip = make_chip(self.cfg, port, self._sleep, lambda: self._clock_ns() / 1e9)
        self.scales = self._chip.init()
        now = self._clock_ns()
        self._next_poll_ns = now + int(self.cfg.poll_ms * 1e6)
        self._last_t_ns = None
        self._fclock = FifoClock(1e9 / self.scales.odr_hz)
        self._emit(DriverEvent(self.cfg.node, EventKind.CONNECTED, now, self.info,
                               {"odr_hz": self.scales.odr_hz, "chip": self.scales.chip}))

    # -- reading
    def _read(self, timeout: float) -> list[ImuSample]:
        now = self._clock_ns()
        if self._chip is None:
            return self._try_reconnect(now, timeout)
        wait_ns = self._next_poll_ns - now
        if wait_ns > timeout * 1e9:
            self._sleep(max(timeout, 0.0))
            return []
        if wait_ns > 0:
            self._sleep(wait_ns / 1e9)
        poll_ns = int(self.cfg.poll_ms * 1e6)
        self._next_poll_ns += poll_ns
        if self._next_poll_ns <= self._clock_ns():  # fell behind: do not burst to catch up
            self._next_poll_ns = self._clock_ns() + poll_ns
        t_read = self._clock_ns()
        try:
            batch = self._chip.read_fifo(mark=self._clock_ns)
        except DriverError as exc:
            return self._lost(t_read, exc)
        t_recv = self._clock_ns()
        return self._samples(batch, t_read, t_recv)

    def _lost(self, t_ns: int, exc: Exception) -> list[ImuSample]:
        self._emit(DriverEvent(self.cfg.node, EventKind.DISCONNECTED, t_ns,
                               f"{self.cfg.node}: lost the chip at {self.cfg.where}: {exc}"))
        self._chip = None
        self._failures = 0
        self._retry_at_ns = t_ns + int(RECONNECT_BACKOFF_S[0] * 1e9)
        return []

    def _try_reconnect(self, now: int, timeout: float) -> list[ImuSample]:
        if now < self._retry_at_ns:
            self._sleep(min(timeout, (self._retry_at_ns - now) / 1e9))
            return []
        try:
            self._init_chip(self._mux, self._lock_id)
        except DriverError as exc:
            self._failures += 1
            back = RECONNECT_BACKOFF_S[min(self._failures, len(RECONNECT_BACKOFF_S) - 1)]
            self._retry_at_ns = self._clock_ns() + int(back * 1e9)
            self._emit(DriverEvent(self.cfg.node, EventKind.ERROR, now,
                                   f"{self.cfg.node}: reconnect failed ({exc}); next try in "
                                   f"{back:g} s"))
        return []

    def _samples(self, batch: icm.FifoBatch, t_read: int, t_recv: int) -> list[ImuSample]:
        assert self.scales is not None
        n = len(batch)
        s = self.scales
        period_ns = 1e9 / s.odr_hz
        if batch.overflow:
            self._emit(DriverEvent(self.cfg.node, EventKind.DROPS, t_read,
                                   f"{self.cfg.node}: FIFO overflowed (the host read too late); "
                                   f"samples were lost",
                                   {"fifo_overflow": True}))
        if n == 0:
            return []
        t = (t_read - (n - 1 - np.arange(n)) * period_ns).astype(np.int64)
        keeps_oldest = getattr(self._chip, "overflow_keeps_oldest", True)
        if batch.overflow and keeps_oldest and self._last_t_ns is not None:
            # Snapshot mode kept the oldest records and dropped the newest: these follow on
            # from the last batch (the fit still holds for them), the gap comes after them.
            t = (self._last_t_ns + (1 + np.arange(n)) * period_ns).astype(np.int64)
            fitted = self._fclock.times(self._seq + np.arange(n))
            if self.cfg.stamp == "fit" and fitted is not None:
                t = fitted
            self._fclock.reset()
        else:
            if self._last_t_ns is not None and (self._after_overflow or batch.overflow):
                lost = max(int(round((int(t[0]) - self._last_t_ns) / period_ns)) - 1, 0)
                self._seq += lost
                self._fclock.reset()  # the record count is an estimate across the gap
                self._emit(DriverEvent(self.cfg.node, EventKind.DROPS, t_read,
                                       f"{self.cfg.node}: about {lost} sample(s) lost in the "
                                       f"FIFO overflow", {"lost": lost}))
            k = self._seq + np.arange(n)
            self._fclock.add(int(k[-1]), t_read, batch.t_counted_ns or t_recv)
            fitted = self._fclock.times(k)
            if self.cfg.stamp == "fit" and fitted is not None:
                t = fitted
        if self._last_t_ns is not None and int(t[0]) <= self._last_t_ns:
            # Stamps never step back (a fit update or a late batch followed by a prompt one).
            t = np.maximum(t, self._last_t_ns + 1 + np.arange(n))
        self._after_overflow = batch.overflow and keeps_oldest
        acc_si = batch.acc.astype(np.float64) * s.acc_mps2_per_lsb
        gyro_si = batch.gyro.astype(np.float64) * s.gyro_rps_per_lsb
        mag_si = batch.mag.astype(np.float64) * s.mag_ut_per_lsb
        out = []
        for i in range(n):
            seq = self._seq + i
            out.append(ImuSample(
                node=self.cfg.node,
                seq=seq,
                t_device_us=int(round(seq * period_ns / 1e3)) & 0xFFFFFFFF,
                t_sample_ns=int(t[i]),
                t_recv_ns=t_recv,
                acc_raw=(int(batch.acc[i, 0]), int(batch.acc[i, 1]), int(batch.acc[i, 2])),
                gyro_raw=(int(batch.gyro[i, 0]), int(batch.gyro[i, 1]), int(batch.gyro[i, 2])),
                mag_raw=(int(batch.mag[i, 0]), int(batch.mag[i, 1]), int(batch.mag[i, 2])),
                acc_mps2=acc_si[i],
                gyro_rps=gyro_si[i],
                mag_ut=mag_si[i],
                temp_c=float(batch.temp_c[i]),
                flags=int(batch.flags[i]),
            ))
        self._seq += n
        self._last_t_ns = int(t[-1])
        return out

    # -- closing
    def _close_bus(self) -> None:
        if self._bus is not None and self._factory is None and DEFAULT_BUS_FACTORY is \
                default_bus_factory:
            with contextlib.suppress(OSError):
                self._bus.close()
        self._bus = None

    def _close(self) -> None:
        if self._chip is not None:
            self._chip.close()
            self._chip = None
        self._close_bus()
