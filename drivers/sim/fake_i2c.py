"""Register-level emulators of the IMU chips, and an ``smbus2.SMBus``-compatible fake bus.

What is emulated (enough that a driver written elsewhere, the PyPI ``icm20948`` library, runs
unchanged against it; see tests/drivers/test_icm20948_thirdparty.py):

* :class:`FakeIcm20948`: user banks through REG_BANK_SEL, register auto-increment (except at
  FIFO_R_W, which a burst read drains), DEVICE_RESET to the datasheet reset values, SLEEP, the
  gyro sample-rate divider as the sample clock (with a configurable clock error in ppm), data
  registers, FIFO (FIFO_EN_1/2, snapshot or stream mode, FIFO_RST, FIFO_COUNTH latching,
  INT_STATUS_2 overflow), and the I2C master: slave 0 periodic reads/writes (and a read on every
  0->1 edge of USER_CTRL.I2C_MST_EN) into EXT_SLV_SENS_DATA, slave 4 one-shot transfers with
  I2C_MST_STATUS.SLV4_DONE/NACK, and bypass mode (the AK09916 then appears on the host bus at
  0x0C, so several chips collide there exactly as on hardware).
* :class:`FakeAk09916`: WIA, continuous modes with their own clock, single measurement, ST1
  DRDY/DOR, ST2 HOFL, reading ST2 ends a read, CNTL3 soft reset.
* :class:`FakeLsm6dso` and :class:`FakeLis3mdl`: see :mod:`drivers.imu.lsm6dso`.
* :class:`FakeTca9548a`: the control register at 0x70..0x77; channels' devices appear on the
  bus when their bit is set; :meth:`FakeTca9548a.channel_bus` gives the per-channel bus the
  kernel's i2c-mux driver would create.
* :class:`FakeSMBus`: read_byte(_data), write_byte(_data), read/write_i2c_block_data (32-byte
  limit, as smbus2 enforces it), i2c_rdwr with smbus2.i2c_msg. A missing address raises
  OSError(EREMOTEIO) like the kernel; two devices at one address answer wired-AND.

Not emulated: the DMP, interrupts pins, self-test, low-power cycling, the accelerometer's own
divider (the gyro divider clocks everything, as it does with ODR_ALIGN_EN), filter responses
(values are the source's values quantised), clock stretching and bus timing.

Samples come from a :class:`MotionSource`: :class:`SyntheticSource` (gravity, a turn about z,
a field, noise) or :class:`BlockSource` (``edge.types.RawImuBlock``s from the simulated rig,
held sample-and-hold on their true times, rescaled from the rig's counts to the chip's range).
Time comes from an injected clock (``time.monotonic_ns`` or a :class:`ManualClock`).
"""

from __future__ import annotations

import ctypes
import errno
import threading
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from smbus2 import i2c_msg

from drivers.imu import icm20948 as icm
from edge.types import GRAVITY_MPS2, ImuScales, RawImuBlock

I2C_M_RD = 0x0001
SMBUS_BLOCK_MAX = 32


# --- time ---------------------------------------------------------------------------------------
class ManualClock:
    """A clock tests drive by hand: ``now_ns()``, ``sleep(s)`` advances it (thread-safe)."""

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self._t = int(start_ns)
        self._lock = threading.Lock()

    def now_ns(self) -> int:
        with self._lock:
            return self._t

    def monotonic(self) -> float:
        return self.now_ns() / 1e9

    def sleep(self, seconds: float) -> None:
        self.advance_ns(int(round(max(seconds, 0.0) * 1e9)))

    def advance_ns(self, dt_ns: int) -> None:
        with self._lock:
            self._t += int(dt_ns)


# --- sample sources -----------------------------------------------------------------------------
@dataclass(frozen=True)
class SiSamples:
    """N samples in SI in the sensor (accel/gyro) frame."""

    acc_mps2: NDArray[np.float64]
    gyro_rps: NDArray[np.float64]
    mag_ut: NDArray[np.float64]
    temp_c: NDArray[np.float64]


class MotionSource(Protocol):
    """What a fake chip measures at given host-clock times (ns)."""

    def at(self, t_ns: NDArray[np.int64]) -> SiSamples: ...


@dataclass(frozen=True)
class SyntheticSource:
    """A sensor at rest z-up (reads +9.81 on z), turning about z at ``yaw_rate_rps``, in a
    field ``mag_ut`` (sensor frame at t=0), with white noise; deterministic per time."""

    yaw_rate_rps: float = 0.0
    mag_ut: tuple[float, float, float] = (20.0, 0.0, -44.0)
    acc_noise_mps2: float = 0.0
    gyro_noise_rps: float = 0.0
    mag_noise_ut: float = 0.0
    temp_c: float = 30.0
    gravity_mps2: tuple[float, float, float] = (0.0, 0.0, GRAVITY_MPS2)
    seed: int = 0

    def at(self, t_ns: NDArray[np.int64]) -> SiSamples:
        t_ns = np.asarray(t_ns, dtype=np.int64)
        n = t_ns.shape[0]
        t = t_ns.astype(np.float64) * 1e-9
        # Noise keyed by time so the same instant always reads the same (repeatable tests).
        rng = np.random.default_rng([self.seed, int(t_ns[0]) if n else 0])
        acc = np.tile(np.asarray(self.gravity_mps2, dtype=np.float64), (n, 1))
        gyro = np.zeros((n, 3))
        gyro[:, 2] = self.yaw_rate_rps
        ang = -self.yaw_rate_rps * t  # the world field turns the other way in the sensor frame
        m0 = np.asarray(self.mag_ut, dtype=np.float64)
        mag = np.empty((n, 3))
        mag[:, 0] = np.cos(ang) * m0[0] - np.sin(ang) * m0[1]
        mag[:, 1] = np.sin(ang) * m0[0] + np.cos(ang) * m0[1]
        mag[:, 2] = m0[2]
        if self.acc_noise_mps2:
            acc = acc + rng.normal(0.0, self.acc_noise_mps2, acc.shape)
        if self.gyro_noise_rps:
            gyro = gyro + rng.normal(0.0, self.gyro_noise_rps, gyro.shape)
        if self.mag_noise_ut:
            mag = mag + rng.normal(0.0, self.mag_noise_ut, mag.shape)
        return SiSamples(acc, gyro, mag, np.full(n, self.temp_c))


class BlockSource:
    """Samples from ``RawImuBlock``s (as the simulated rig makes them) with the scales they were
    made with; held from each block sample's true time until the next (zero-order hold).

    ``t_offset_ns`` maps the rig's ideal clock to the host clock the fake chip runs on.
    Raises ValueError for empty input or times that go backwards.
    """

    def __init__(self, blocks: Iterable[RawImuBlock], scales: ImuScales,
                 t_offset_ns: int = 0) -> None:
        blocks = list(blocks)
        if not blocks:
            raise ValueError("BlockSource needs at least one RawImuBlock")
        t = np.concatenate([b.t_true_ns for b in blocks]).astype(np.int64) + int(t_offset_ns)
        if np.any(np.diff(t) < 0):
            raise ValueError("RawImuBlock times go backwards")
        self.t_ns = t
        def cat(name: str) -> NDArray[np.float64]:
            return np.concatenate([getattr(b, name) for b in blocks]).astype(np.float64)

        self.acc = cat("acc") * scales.acc_mps2_per_lsb
        self.gyro = cat("gyro") * scales.gyro_rps_per_lsb
        self.mag = cat("mag") * scales.mag_ut_per_lsb
        self.temp = np.concatenate([b.temp_c for b in blocks]).astype(np.float64)

    def at(self, t_ns: NDArray[np.int64]) -> SiSamples:
        i = np.searchsorted(self.t_ns, np.asarray(t_ns, dtype=np.int64), side="right") - 1
        i = np.clip(i, 0, self.t_ns.shape[0] - 1)
        return SiSamples(self.acc[i], self.gyro[i], self.mag[i], self.temp[i])


# --- the device seam ----------------------------------------------------------------------------
class I2cTarget(Protocol):
    """A device on the fake bus: one I2C write (bytes after the address) or read (n bytes)."""

    def i2c_write(self, data: bytes) -> None: ...

    def i2c_read(self, n: int) -> bytes: ...

    def aux_targets(self) -> dict[int, I2cTarget]: ...


def _i16(values: NDArray[np.float64], lo: int = -32768, hi: int = 32767) -> NDArray[np.int64]:
    return np.clip(np.rint(values), lo, hi).astype(np.int64)


class _PointerRegisters:
    """The host-bus side shared by the register-level chips: a write's first byte sets the
    register pointer, later bytes are written from it, reads come from it, and the pointer moves
    by the chip's own auto-increment rule (``_next``). Subclasses provide ``lock``, ``ptr``,
    ``advance()``, ``read_reg`` and ``write_reg``."""

    lock: threading.RLock
    ptr: int

    def advance(self) -> None:
        raise NotImplementedError

    def read_reg(self, addr: int) -> int:
        raise NotImplementedError

    def write_reg(self, addr: int, value: int) -> None:
        raise NotImplementedError

    def _set_pointer(self, first: int) -> None:
        self.ptr = first & 0x7F

    def _next(self, addr: int) -> int:
        return (addr + 1) & 0x7F

    def i2c_write(self, data: bytes) -> None:
        with self.lock:
            self.advance()
            if not data:
                return
            self._set_pointer(data[0])
            for value in data[1:]:
                self.write_reg(self.ptr, value)
                self.ptr = self._next(self.ptr)

    def i2c_read(self, n: int) -> bytes:
        with self.lock:
            self.advance()
            out = bytearray()
            for _ in range(n):
                out.append(self.read_reg(self.ptr))
                self.ptr = self._next(self.ptr)
            return bytes(out)

    def aux_targets(self) -> dict[int, I2cTarget]:
        return {}


# --- AK09916 ------------------------------------------------------------------------------------
class FakeAk09916:
    """The AK09916 magnetometer die inside an ICM-20948 (registers per its datasheet 9.3)."""

    def __init__(self, source: MotionSource, now_ns: Callable[[], int]) -> None:
        self.source = source
        self.now_ns = now_ns
        self._ptr = 0
        self.reset()

    def reset(self) -> None:
        self.regs = bytearray(0x40)
        for r in icm.AK09916_MAP.registers:
            self.regs[r.addr] = r.reset
        self.mode = 0
        self._anchor_ns = 0
        self._k = 0
        self.measurements = 0

    def _measure(self, t_ns: int) -> None:
        s = self.source.at(np.array([t_ns], dtype=np.int64))
        m = s.mag_ut[0] / icm.MAG_UT_PER_LSB
        ak = np.array([m[0], -m[1], -m[2]])  # sensor frame -> AK09916 axes (see mag_to_body)
        counts = _i16(ak, -32752, 32752)
        st1 = self.regs[0x10]
        if st1 & 0x01:
            st1 |= 0x02  # DOR: the previous result was never read
        self.regs[0x10] = st1 | 0x01
        for i, c in enumerate(counts):
            self.regs[0x11 + 2 * i: 0x13 + 2 * i] = int(c).to_bytes(2, "little", signed=True)
        self.regs[0x18] = 0x08 if np.any(np.abs(ak) >= 32752) else 0x00  # HOFL
        self.measurements += 1
        if self.mode == icm.AK09916_MODES["single"]:
            self.mode = 0
            self.regs[0x31] = 0

    def advance(self, t_ns: int) -> None:
        """Run the continuous-mode clock up to ``t_ns``."""
        rate = icm.AK09916_MODE_RATE_HZ.get(self.mode)
        if rate is None:
            return
        period = int(1e9 / rate)
        last = None
        while self._anchor_ns + self._k * period <= t_ns:
            last = self._anchor_ns + self._k * period
            self._k += 1
            if self._k > 100_000:
                break
        if last is not None:
            self._measure(last)

    def write_reg(self, addr: int, value: int) -> None:
        if addr == 0x31:
            self.mode = value & 0x1F
            self.regs[0x31] = self.mode
            self._anchor_ns = self.now_ns()
            self._k = 1
            if self.mode == icm.AK09916_MODES["single"]:
                self._measure(self.now_ns())
        elif addr == 0x32:
            if value & 0x01:
                self.reset()  # SRST reads back 0 once the reset is done
        # other registers are read only

    def read_reg(self, addr: int) -> int:
        addr &= 0x3F
        value = self.regs[addr]
        if addr == 0x18:  # reading ST2 ends the read: DRDY and DOR clear (datasheet 9.4.3.2)
            self.regs[0x10] &= ~0x03 & 0xFF
        return value

    # host-bus access (bypass mode)
    def i2c_write(self, data: bytes) -> None:
        if not data:
            return
        self._ptr = data[0]
        for i, b in enumerate(data[1:]):
            self.write_reg(self._ptr + i, b)

    def i2c_read(self, n: int) -> bytes:
        self.advance(self.now_ns())
        out = bytes(self.read_reg(self._ptr + i) for i in range(n))
        self._ptr = (self._ptr + n) & 0x3F
        return out

    def aux_targets(self) -> dict[int, I2cTarget]:
        return {}


# --- ICM-20948 ----------------------------------------------------------------------------------
_M = icm.ICM20948_MAP


def _addr(name: str) -> int:
    return _M[name].addr


class FakeIcm20948(_PointerRegisters):
    """Register-level ICM-20948 (see the module docstring). ``clock_ppm`` makes the chip's
    sample clock fast (positive) or slow; ``who_am_i`` lets a test plant a wrong chip."""

    def __init__(
        self,
        source: MotionSource | None = None,
        now_ns: Callable[[], int] | None = None,
        *,
        clock_ppm: float = 0.0,
        who_am_i: int = icm.WHO_AM_I_VALUE,
        fifo_size: int = icm.FIFO_SIZE_BYTES,
        has_mag: bool = True,
    ) -> None:
        import time

        self.source: MotionSource = source or SyntheticSource()
        self.now_ns = now_ns or time.monotonic_ns
        self.clock_ppm = clock_ppm
        self.who_am_i = who_am_i
        self.fifo_size = fifo_size
        self.ak = FakeAk09916(self.source, self.now_ns) if has_mag else None
        self.lock = threading.RLock()
        self.samples = 0
        self.reset()

    # -- state
    def reset(self) -> None:
        self.banks = [bytearray(128) for _ in range(4)]
        for r in _M.registers:
            if r.name != "REG_BANK_SEL":
                self.banks[r.bank][r.addr] = r.reset
        self.banks[0][_addr("WHO_AM_I")] = self.who_am_i
        self.bank = 0
        self.ptr = 0
        self.fifo: deque[int] = deque()
        #: True (source-clock) time of every record pushed into the FIFO, for tests.
        self.pushed_times: list[int] = []
        self._count_latch = 0
        self._anchor_ns = self.now_ns()
        self._k = 1
        self.resets = getattr(self, "resets", -1) + 1

    def _reg(self, name: str) -> int:
        r = _M[name]
        return self.banks[r.bank][r.addr]

    def _set(self, name: str, value: int) -> None:
        r = _M[name]
        self.banks[r.bank][r.addr] = value & 0xFF

    @property
    def asleep(self) -> bool:
        return bool(self._reg("PWR_MGMT_1") & 0x40)

    @property
    def period_ns(self) -> float:
        div = self._reg("GYRO_SMPLRT_DIV")
        return 1e9 * (1 + div) / icm.BASE_RATE_HZ / (1.0 + self.clock_ppm * 1e-6)

    def _reanchor(self) -> None:
        self._anchor_ns = self.now_ns()
        self._k = 1

    # -- time
    def advance(self) -> None:
        """Produce every sample due by now."""
        now = self.now_ns()
        if self.asleep:
            self._anchor_ns, self._k = now, 1
            return
        period = self.period_ns
        due = int((now - self._anchor_ns) // period) - self._k + 1
        if due <= 0:
            return
        if due > 4 * self.fifo_size:  # a long idle: the skipped samples would overflow anyway
            self._k += due - 4 * self.fifo_size
            self._overflow()
            due = 4 * self.fifo_size
        ks = self._k + np.arange(due)
        ts = (self._anchor_ns + ks * period).astype(np.int64)
        values = self.source.at(ts)
        for j in range(due):
            self._tick(int(ts[j]), values, j)
        self._k += due

    def _tick(self, t_ns: int, v: SiSamples, j: int) -> None:
        b0 = self.banks[0]
        acc_fs = (self._reg("ACCEL_CONFIG") >> 1) & 0x03
        gyro_fs = (self._reg("GYRO_CONFIG_1") >> 1) & 0x03
        acc = _i16(v.acc_mps2[j] / icm.ACCEL_RANGES.by_code(acc_fs).si_per_lsb)
        gyro = _i16(v.gyro_rps[j] / icm.GYRO_RANGES.by_code(gyro_fs).si_per_lsb)
        temp = _i16(np.array([(v.temp_c[j] - icm.TEMP_OFFSET_C) * icm.TEMP_SENSITIVITY_LSB_PER_C]))
        pwr2 = self._reg("PWR_MGMT_2")
        if pwr2 & 0x38:
            acc[:] = 0
        if pwr2 & 0x07:
            gyro[:] = 0
        words = list(acc) + list(gyro) + [int(temp[0])]
        data = b"".join(int(w).to_bytes(2, "big", signed=True) for w in words)
        b0[0x2D:0x3B] = data
        self.samples += 1
        if self.ak is not None:
            self.ak.advance(t_ns)
        user = self._reg("USER_CTRL")
        if user & 0x20:
            self._run_slave0(t_ns)
        b0[_addr("INT_STATUS_1")] |= 0x01
        if user & 0x40:
            self._fifo_push(t_ns)

    def _fifo_push(self, t_ns: int) -> None:
        en2 = self._reg("FIFO_EN_2")
        en1 = self._reg("FIFO_EN_1")
        b0 = self.banks[0]
        rec = bytearray()
        if en2 & 0x10:
            rec += b0[0x2D:0x33]
        for bit, off in ((0x02, 0x33), (0x04, 0x35), (0x08, 0x37)):
            if en2 & bit:
                rec += b0[off:off + 2]
        if en2 & 0x01:
            rec += b0[0x39:0x3B]
        # slave data in order SLV0..3, each its configured length, from EXT_SLV_SENS_DATA
        pos = 0x3B
        for slv in range(4):
            ctrl = self.banks[3][0x05 + 4 * slv] if slv < 3 else self.banks[3][0x11]
            length = ctrl & 0x0F if ctrl & 0x80 else 0
            if en1 & (1 << slv):
                rec += b0[pos:pos + length]
            pos += length
        if not rec:
            return
        if len(self.fifo) + len(rec) > self.fifo_size:
            self._overflow()
            if self._reg("FIFO_MODE") & 0x1F:
                return  # snapshot: stop writing when full
            for _ in range(len(self.fifo) + len(rec) - self.fifo_size):
                self.fifo.popleft()  # stream: overwrite the oldest bytes (misaligns records)
        self.fifo.extend(rec)
        self.pushed_times.append(t_ns)

    def _overflow(self) -> None:
        self.banks[0][_addr("INT_STATUS_2")] |= 0x1F

    # -- the I2C master
    def _aux_read(self, addr7: int, reg: int, n: int) -> bytes | None:
        if self.ak is None or addr7 != icm.AK09916_ADDR:
            return None
        return bytes(self.ak.read_reg(reg + i) for i in range(n))

    def _aux_write(self, addr7: int, reg: int, value: int) -> bool:
        if self.ak is None or addr7 != icm.AK09916_ADDR:
            return False
        self.ak.write_reg(reg, value)
        return True

    def _run_slave0(self, t_ns: int | None = None) -> None:
        b3 = self.banks[3]
        ctrl = b3[0x05]
        if not ctrl & 0x80:
            return
        a = b3[0x03]
        reg = b3[0x04]
        n = ctrl & 0x0F
        if self.ak is not None:  # at the sample's time: catch-up ticks are in the past
            self.ak.advance(self.now_ns() if t_ns is None else t_ns)
        if a & 0x80:
            data = self._aux_read(a & 0x7F, reg, n)
            if data is None:
                self.banks[0][_addr("I2C_MST_STATUS")] |= 0x01
                return
            if ctrl & 0x40:  # BYTE_SW: swap bytes of each word
                sw = bytearray(data)
                for i in range(0, n - 1, 2):
                    sw[i], sw[i + 1] = sw[i + 1], sw[i]
                data = bytes(sw)
            self.banks[0][0x3B:0x3B + n] = data
        else:
            if not self._aux_write(a & 0x7F, reg, b3[0x06]):
                self.banks[0][_addr("I2C_MST_STATUS")] |= 0x01

    def _run_slave4(self) -> None:
        b3 = self.banks[3]
        a = b3[0x13]
        reg = b3[0x14]
        status = _addr("I2C_MST_STATUS")
        if self.ak is not None:
            self.ak.advance(self.now_ns())
        if a & 0x80:
            data = self._aux_read(a & 0x7F, reg, 1)
            if data is None:
                self.banks[0][status] |= 0x10
            else:
                b3[0x17] = data[0]
        elif not self._aux_write(a & 0x7F, reg, b3[0x16]):
            self.banks[0][status] |= 0x10
        self.banks[0][status] |= 0x40  # SLV4_DONE
        b3[0x15] &= 0x7F  # a one-shot transfer: SLV4_EN clears itself

    # -- register access
    def read_reg(self, addr: int) -> int:
        addr &= 0x7F
        if addr == 0x7F:
            return self.bank << 4
        b = self.banks[self.bank]
        if self.bank == 0:
            if addr == _addr("FIFO_COUNTH"):
                self._count_latch = len(self.fifo)
                return (self._count_latch >> 8) & 0x1F
            if addr == _addr("FIFO_COUNTL"):
                return self._count_latch & 0xFF
            if addr == _addr("FIFO_R_W"):
                return self.fifo.popleft() if self.fifo else 0xFF
            if addr in (_addr("INT_STATUS_1"), _addr("INT_STATUS_2"), _addr("I2C_MST_STATUS")):
                value = b[addr]
                b[addr] = 0
                return value
        return b[addr]

    def write_reg(self, addr: int, value: int) -> None:
        addr &= 0x7F
        value &= 0xFF
        if addr == 0x7F:
            self.bank = (value >> 4) & 0x03
            return
        bank = self.bank
        reg = _M.at(bank, addr)
        if reg is not None and reg.access in ("r", "rc"):
            return
        b = self.banks[bank]
        if bank == 0:
            if addr == _addr("PWR_MGMT_1"):
                if value & 0x80:
                    self.reset()
                    if self.ak is not None:
                        self.ak.reset()
                    return
                was_asleep = self.asleep
                b[addr] = value
                if was_asleep and not self.asleep:
                    self._reanchor()
                return
            if addr == _addr("FIFO_RST"):
                if value & 0x1F:
                    self.fifo.clear()
                b[addr] = value
                return
            if addr == _addr("USER_CTRL"):
                rising = (value & 0x20) and not (b[addr] & 0x20)
                b[addr] = value & ~0x0E & 0xFF  # the reset bits clear themselves
                if value & 0x02:
                    self.banks[0][_addr("I2C_MST_STATUS")] = 0
                if rising:
                    self._run_slave0()
                    if self.banks[3][0x15] & 0x80:
                        self._run_slave4()
                return
            if addr == _addr("FIFO_R_W"):
                if len(self.fifo) < self.fifo_size:
                    self.fifo.append(value)
                return
        b[addr] = value
        if bank == 2 and addr == _addr("GYRO_SMPLRT_DIV"):
            self._reanchor()
        if bank == 3 and addr == 0x15 and value & 0x80 and self._reg("USER_CTRL") & 0x20:
            self._run_slave4()

    # -- I2cTarget
    def _next(self, addr: int) -> int:
        if addr == _addr("FIFO_R_W") and self.bank == 0:
            return addr  # burst access to the FIFO stays on FIFO_R_W
        return (addr + 1) & 0x7F

    def aux_targets(self) -> dict[int, I2cTarget]:
        """In bypass mode (INT_PIN_CFG.BYPASS_EN) the AK09916 is on the host bus at 0x0C."""
        if self.ak is not None and self.banks[0][_addr("INT_PIN_CFG")] & 0x02:
            return {icm.AK09916_ADDR: self.ak}
        return {}


# --- TCA9548A -----------------------------------------------------------------------------------
class FakeTca9548a:
    """TI TCA9548A 1-to-8 switch: one control byte, bit n connects channel n (datasheet 8.6)."""

    def __init__(self, channels: dict[int, dict[int, Any]] | None = None) -> None:
        self.channels: dict[int, dict[int, Any]] = {c: {} for c in range(8)}
        for c, devs in (channels or {}).items():
            if not 0 <= c < 8:
                raise ValueError(f"TCA9548A has channels 0..7, not {c}")
            self.channels[c] = dict(devs)
        self.control = 0x00  # power-on: no channel selected
        self.writes = 0

    def i2c_write(self, data: bytes) -> None:
        if data:
            self.control = data[-1]
            self.writes += 1

    def i2c_read(self, n: int) -> bytes:
        return bytes([self.control]) * n

    def aux_targets(self) -> dict[int, I2cTarget]:
        return {}

    def downstream(self) -> list[dict[int, Any]]:
        return [self.channels[c] for c in range(8) if self.control & (1 << c)]

    def channel_bus(self, channel: int) -> FakeSMBus:
        """The bus the kernel's i2c-mux driver exposes as /dev/i2c-N for ``channel``."""
        return FakeSMBus(self.channels[channel])


# --- the bus ------------------------------------------------------------------------------------
class FakeSMBus:
    """An ``smbus2.SMBus`` stand-in over fake targets keyed by 7-bit address.

    Counts transactions per kind in ``stats`` (tests check that long reads use ``i2c_rdwr``)
    and the SCL clocks the traffic needs in ``scl_clocks`` (bus load at a given clock rate).
    """

    def __init__(self, devices: dict[int, Any] | None = None) -> None:
        self.devices: dict[int, Any] = dict(devices or {})
        self.lock = threading.RLock()
        self.stats: dict[str, int] = {}
        self.closed = False
        self.fd = -1
        #: SCL clock cycles the traffic so far would take on a real bus (bus-load estimates).
        self.scl_clocks = 0

    # -- routing
    def _targets(self, addr: int) -> list[Any]:
        found: list[Any] = []

        def visit(devs: dict[int, Any]) -> None:
            for a, dev in devs.items():
                if a == addr:
                    found.append(dev)
                aux = dev.aux_targets()
                if addr in aux:
                    found.append(aux[addr])
                if isinstance(dev, FakeTca9548a):
                    for chan in dev.downstream():
                        visit(chan)

        visit(self.devices)
        return found

    def _resolve(self, addr: int) -> list[Any]:
        if self.closed:
            raise OSError(errno.EBADF, "Bad file descriptor (bus closed)")
        if not 0x03 <= addr <= 0x77:
            raise OSError(errno.EINVAL, f"Invalid argument (address {addr:#04x})")
        t = self._targets(addr)
        if not t:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        return t

    def _clocks(self, payload: int) -> None:
        # one message on the wire: START (or repeated START), address byte, payload bytes, each
        # 8 bits + ACK = 9 SCL clocks, and ~1 clock for STOP
        self.scl_clocks += 1 + 9 * (1 + payload) + 1

    def _write(self, addr: int, data: bytes) -> None:
        targets = self._resolve(addr)
        self._clocks(len(data))
        for t in targets:
            t.i2c_write(bytes(data))

    def _read(self, addr: int, n: int) -> bytes:
        targets = self._resolve(addr)
        self._clocks(n)
        outs = [t.i2c_read(n) for t in targets]
        if len(outs) == 1:
            return outs[0]
        # several devices drive one open-drain bus: the line is low when any pulls it low
        merged = bytearray(b"\xff" * n)
        for o in outs:
            for i, b in enumerate(o):
                merged[i] &= b
        return bytes(merged)

    def _count(self, kind: str) -> None:
        self.stats[kind] = self.stats.get(kind, 0) + 1

    # -- smbus2 API
    def read_byte(self, i2c_addr: int, force: bool | None = None) -> int:
        with self.lock:
            self._count("read_byte")
            return self._read(i2c_addr, 1)[0]

    def write_byte(self, i2c_addr: int, value: int, force: bool | None = None) -> None:
        with self.lock:
            self._count("write_byte")
            self._write(i2c_addr, bytes([value & 0xFF]))

    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        with self.lock:
            self._count("read_byte_data")
            self._write(i2c_addr, bytes([register]))
            return self._read(i2c_addr, 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int,
                        force: bool | None = None) -> None:
        with self.lock:
            self._count("write_byte_data")
            self._write(i2c_addr, bytes([register, value & 0xFF]))

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int,
                            force: bool | None = None) -> list[int]:
        if length > SMBUS_BLOCK_MAX:
            raise ValueError(f"Desired block length over {SMBUS_BLOCK_MAX} bytes")
        with self.lock:
            self._count("read_i2c_block_data")
            self._write(i2c_addr, bytes([register]))
            return list(self._read(i2c_addr, length))

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Sequence[int],
                             force: bool | None = None) -> None:
        if len(data) > SMBUS_BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {SMBUS_BLOCK_MAX} bytes")
        with self.lock:
            self._count("write_i2c_block_data")
            self._write(i2c_addr, bytes([register, *[d & 0xFF for d in data]]))

    def i2c_rdwr(self, *i2c_msgs: i2c_msg) -> None:
        with self.lock:
            self._count("i2c_rdwr")
            for m in i2c_msgs:
                if m.flags & I2C_M_RD:
                    data = self._read(m.addr, m.len)
                    ctypes.memmove(m.buf, data, m.len)
                else:
                    self._write(m.addr, bytes(m))

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> FakeSMBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_icm_rig(
    n_chips: int = 5,
    *,
    now_ns: Callable[[], int] | None = None,
    sources: Sequence[MotionSource] | None = None,
    mux_addr: int = 0x70,
    chip_addr: int = 0x68,
    clock_ppm: Sequence[float] | None = None,
    fifo_size: int = icm.FIFO_SIZE_BYTES,
) -> tuple[FakeSMBus, FakeTca9548a, list[FakeIcm20948]]:
    """The product's wiring: ``n_chips`` ICM-20948 at ``chip_addr`` on TCA9548A channels 0..n-1.
    ``fifo_size`` 4096 models the parts that report a 4 KB FIFO (see icm20948.FIFO_SIZE_BYTES)."""
    chips = [
        FakeIcm20948(
            sources[i] if sources else SyntheticSource(seed=i),
            now_ns,
            clock_ppm=clock_ppm[i] if clock_ppm else 0.0,
            fifo_size=fifo_size,
        )
        for i in range(n_chips)
    ]
    mux = FakeTca9548a({i: {chip_addr: chips[i]} for i in range(n_chips)})
    return FakeSMBus({mux_addr: mux}), mux, chips


# --- LSM6DSO + LIS3MDL --------------------------------------------------------------------------
class FakeLsm6dso(_PointerRegisters):
    """Register-level LSM6DSO: IF_INC auto-increment, SW_RESET, ODR/FS from CTRL1_XL/CTRL2_G,
    data registers, the tagged FIFO (BDR from FIFO_CTRL3, bypass/FIFO/continuous modes,
    DIFF_FIFO and overrun in FIFO_STATUS1/2, the 0x78..0x7E read window rolling back)."""

    def __init__(self, source: MotionSource | None = None,
                 now_ns: Callable[[], int] | None = None, *, clock_ppm: float = 0.0,
                 who_am_i: int | None = None) -> None:
        import time

        from drivers.imu import lsm6dso as st

        self.st = st
        self.source: MotionSource = source or SyntheticSource()
        self.now_ns = now_ns or time.monotonic_ns
        self.clock_ppm = clock_ppm
        self.who_am_i = st.LSM6DSO_WHO_AM_I if who_am_i is None else who_am_i
        self.lock = threading.RLock()
        self.samples = 0
        self.reset()

    def reset(self) -> None:
        self.regs = bytearray(128)
        for r in self.st.LSM6DSO_MAP.registers:
            self.regs[r.addr] = r.reset
        self.regs[0x0F] = self.who_am_i
        self.ptr = 0
        self.fifo: deque[bytes] = deque()
        self._word = bytes(7)
        self._tag_cnt = 0
        self._ovr_latched = False
        self._anchor_ns = self.now_ns()
        self._k = 1
        self._running_code = 0
        #: True time of every sample slot batched into the FIFO, for tests.
        self.pushed_times: list[int] = []

    @property
    def odr_code(self) -> int:
        return max(self.regs[0x10] >> 4, self.regs[0x11] >> 4)

    def advance(self) -> None:
        now = self.now_ns()
        code = self.odr_code
        if code != self._running_code:
            self._running_code = code
            self._anchor_ns, self._k = now, 1
        if code not in self.st.ODR_CODES:
            self._anchor_ns, self._k = now, 1
            return
        period = 1e9 / self.st.ODR_CODES[code] / (1.0 + self.clock_ppm * 1e-6)
        due = int((now - self._anchor_ns) // period) - self._k + 1
        if due <= 0:
            return
        cap = 4 * self.st.FIFO_WORDS
        if due > cap:
            self._k += due - cap
            due = cap
        ts = (self._anchor_ns + (self._k + np.arange(due)) * period).astype(np.int64)
        v = self.source.at(ts)
        for j in range(due):
            self._tick(v, j, int(ts[j]))
        self._k += due

    def _tick(self, v: SiSamples, j: int, t_ns: int = 0) -> None:
        st = self.st
        fs_xl = (self.regs[0x10] >> 2) & 0x03
        fs_g = (self.regs[0x11] >> 2) & 0x03
        acc = _i16(v.acc_mps2[j] / st.ACCEL_RANGES.by_code(fs_xl).si_per_lsb)
        gyro = _i16(v.gyro_rps[j] / st.GYRO_RANGES.by_code(fs_g).si_per_lsb)
        temp = int(_i16(np.array([(v.temp_c[j] - st.TEMP_ZERO_C) * st.TEMP_LSB_PER_C]))[0])
        g = b"".join(int(x).to_bytes(2, "little", signed=True) for x in gyro)
        a = b"".join(int(x).to_bytes(2, "little", signed=True) for x in acc)
        self.regs[0x20:0x22] = temp.to_bytes(2, "little", signed=True)
        self.regs[0x22:0x28] = g
        self.regs[0x28:0x2E] = a
        self.regs[0x1E] |= 0x07
        self.samples += 1
        mode = self.regs[0x0A] & 0x07
        bdr = self.regs[0x09]
        if mode in (1, 6):
            self._tag_cnt = (self._tag_cnt + 1) & 0x03
            if bdr >> 4:
                self._push(st.TAG_GYRO, g, mode)
            if bdr & 0x0F:
                self._push(st.TAG_ACCEL, a, mode)
            self.pushed_times.append(t_ns)

    def _push(self, tag: int, data: bytes, mode: int) -> None:
        t = (tag << 3) | (self._tag_cnt << 1)
        t |= bin(t).count("1") & 1  # TAG_PARITY (emulated as odd parity of the other bits)
        if len(self.fifo) >= self.st.FIFO_WORDS:
            self._ovr_latched = True
            if mode == 1:
                return  # FIFO mode: stop when full
            self.fifo.popleft()  # continuous: the oldest word goes
        self.fifo.append(bytes([t]) + data)

    def read_reg(self, addr: int) -> int:
        if addr == 0x3A:
            return len(self.fifo) & 0xFF
        if addr == 0x3B:
            n = len(self.fifo)
            value = ((n >> 8) & 0x03) | (0x08 if self._ovr_latched else 0) | \
                (0x60 if self._ovr_latched and n >= self.st.FIFO_WORDS else 0)
            self._ovr_latched = False  # FIFO_OVR_LATCHED resets on reading FIFO_STATUS2
            return value
        if addr == 0x78:
            self._word = self.fifo.popleft() if self.fifo else bytes(7)
            return self._word[0]
        if 0x79 <= addr <= 0x7E:
            return self._word[addr - 0x78]
        if addr == 0x1E:
            value = self.regs[addr]
            self.regs[addr] = 0
            return value
        return self.regs[addr]

    def write_reg(self, addr: int, value: int) -> None:
        reg = self.st.LSM6DSO_MAP.at(0, addr)
        if reg is not None and reg.access == "r":
            return
        if addr == 0x12 and value & 0x01:
            self.reset()
            return
        if addr == 0x0A and (value & 0x07) == 0:
            self.fifo.clear()  # bypass mode empties the FIFO
        self.regs[addr] = value

    def _next(self, addr: int) -> int:
        if not self.regs[0x12] & 0x04:  # IF_INC off: the address stays
            return addr
        if addr == 0x7E:
            return 0x78  # the FIFO output window rolls back
        return (addr + 1) & 0x7F


class FakeLis3mdl(_PointerRegisters):
    """Register-level LIS3MDL: WHO_AM_I, continuous/single/power-down, DO rate, FS, STATUS_REG
    ZYXDA/ZYXOR, little-endian output, auto-increment only with sub-address bit 7 set."""

    def __init__(self, source: MotionSource | None = None,
                 now_ns: Callable[[], int] | None = None, *,
                 axes: tuple[int, int, int] = (0, 1, 2)) -> None:
        import time

        from drivers.imu import lsm6dso as st

        self.st = st
        self.source: MotionSource = source or SyntheticSource()
        self.now_ns = now_ns or time.monotonic_ns
        self.axes = axes
        self.lock = threading.RLock()
        self.reset()

    def reset(self) -> None:
        self.regs = bytearray(0x40)
        for r in self.st.LIS3MDL_MAP.registers:
            self.regs[r.addr] = r.reset
        self.ptr = 0
        self.inc = False
        self._anchor_ns = self.now_ns()
        self._k = 1
        self.measurements = 0

    def _measure(self, t_ns: int) -> None:
        fs = (self.regs[0x21] >> 5) & 0x03
        m = self.source.at(np.array([t_ns], dtype=np.int64)).mag_ut[0]
        m = m[list(self.axes)] / self.st.MAG_RANGES.by_code(fs).si_per_lsb
        counts = _i16(m)
        if self.regs[0x27] & 0x08:
            self.regs[0x27] |= 0x80  # ZYXOR: the last result was overwritten unread
        self.regs[0x27] |= 0x0F
        self.regs[0x28:0x2E] = b"".join(int(c).to_bytes(2, "little", signed=True)
                                        for c in counts)
        self.measurements += 1

    def advance(self) -> None:
        now = self.now_ns()
        if self.regs[0x22] & 0x03 != 0:  # not continuous
            self._anchor_ns, self._k = now, 1
            return
        rate = self.st.LIS3MDL_DO_HZ[(self.regs[0x20] >> 2) & 0x07]
        period = 1e9 / rate
        due = int((now - self._anchor_ns) // period) - self._k + 1
        if due > 0:
            self._k += due
            self._measure(int(self._anchor_ns + (self._k - 1) * period))

    def write_reg(self, addr: int, value: int) -> None:
        if addr == 0x21 and value & 0x04:
            self.reset()
            return
        if addr == 0x22 and (value & 0x03) == 0x01:
            self.regs[addr] = value
            self._measure(self.now_ns())
            self.regs[addr] = (value & ~0x03) | 0x03  # single -> idle after the conversion
            return
        reg = self.st.LIS3MDL_MAP.at(0, addr)
        if reg is not None and reg.access == "r":
            return
        self.regs[addr] = value
        if addr == 0x22:
            self._anchor_ns, self._k = self.now_ns(), 1

    def read_reg(self, addr: int) -> int:
        value = self.regs[addr & 0x3F]
        if addr == 0x2D:  # reading the last output byte ends the set: ZYXDA clears
            self.regs[0x27] = 0
        return value

    def _set_pointer(self, first: int) -> None:
        # the sub-address MSB asks for auto-increment (LIS3MDL datasheet, I2C operation)
        self.inc = bool(first & 0x80)
        self.ptr = first & 0x3F

    def _next(self, addr: int) -> int:
        return (addr + 1) & 0x3F if self.inc else addr


def make_st_rig(
    n_nodes: int = 5, *, now_ns: Callable[[], int] | None = None,
    sources: Sequence[MotionSource] | None = None, mux_addr: int = 0x70,
) -> tuple[FakeSMBus, FakeTca9548a, list[tuple[FakeLsm6dso, FakeLis3mdl]]]:
    """``n_nodes`` LSM6DSO (0x6A) + LIS3MDL (0x1C) pairs on TCA9548A channels 0..n-1."""
    nodes = []
    for i in range(n_nodes):
        src = sources[i] if sources else SyntheticSource(seed=i)
        nodes.append((FakeLsm6dso(src, now_ns), FakeLis3mdl(src, now_ns)))
    mux = FakeTca9548a({i: {0x6A: a, 0x1C: m} for i, (a, m) in enumerate(nodes)})
    return FakeSMBus({mux_addr: mux}), mux, nodes
