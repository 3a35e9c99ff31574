"""TDK InvenSense ICM-20948 9-axis IMU (accelerometer + gyroscope + AK09916 magnetometer), over I2C.

Written from the ICM-20948 datasheet (DS-000189 rev 1.3: register map section 7, bank 0/2/3
descriptions sections 8-10, sensitivity tables 1-2) and the AK09916 datasheet (register map
section 9). Where public drivers and the datasheet disagree, the choice is stated at the place.

What the driver does, in order (:meth:`Icm20948.init`):

1. Probe WHO_AM_I (bank 0, 0x00) == 0xEA; the error names bus, address, value read, expected.
2. DEVICE_RESET, wait, wake with CLKSEL=1 (auto: PLL when ready, else internal oscillator).
3. Bank 2: sample-rate dividers (ODR = 1125 Hz / (1 + div); div = 4 gives 225 Hz), low-pass
   filters and full-scale ranges (default +-8 g, +-2000 dps), read back and checked.
4. The AK09916 through the chip's own I2C master (bank 3), never bypass mode: with
   INT_PIN_CFG.BYPASS_EN every chip's magnetometer answers at 0x0C on the host bus, so five nodes
   collide there. One-shot configuration transfers go through slave 4 (I2C_SLV4_*, which runs
   once and reports I2C_SLV4_DONE); the periodic read of ST1..ST2 (9 bytes) goes through slave 0
   into EXT_SLV_SENS_DATA_00 and from there into the FIFO, so magnetometer data is sampled on
   the same clock as the inertial data. ST1.DRDY tells fresh from repeated magnetometer data.
5. FIFO: accel, gyro, temperature and the slave-0 bytes, 23 bytes per record, snapshot mode
   (when full the chip stops writing, so records stay aligned; an overflow is reported and the
   FIFO reset, rather than silently misaligned as stream mode can be).

Gyro ODR note: the datasheet text gives 1.1 kHz / (1 + GYRO_SMPLRT_DIV) for the gyro and
1.125 kHz / (1 + ACCEL_SMPLRT_DIV) for the accelerometer; widely used drivers (PX4's icm20948,
SparkFun's "mySmplrt.g = 4; // 225Hz") treat both as 1125 Hz. We set both dividers to the same
value with ODR_ALIGN_EN and take 1125 Hz as nominal; the clock-sync layer measures the true rate.

FIFO order assumption: records follow register order (accel 0x2D, gyro 0x33, temp 0x39,
EXT_SLV_SENS_DATA 0x3B) as on the MPU-9250 family; the HIL at-rest norm test would catch a
different order on real silicon.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.errors import DeviceMismatch, DeviceNotFound, DriverError
from drivers.imu.registers import (
    Field,
    RangeOption,
    RangeTable,
    Register,
    RegisterDevice,
    RegisterMap,
    RegisterPort,
)
from edge.types import ImuScales, SampleFlags

F = Field
R = Register

WHO_AM_I_VALUE = 0xEA
AK09916_ADDR = 0x0C
AK09916_WIA2_VALUE = 0x09
I2C_ADDRESSES = (0x68, 0x69)  # AD0 low / high
#: Internal sample clock the dividers divide (see the module docstring about the gyro).
BASE_RATE_HZ = 1125.0
#: FIFO size from the datasheet (section 4.19 "FIFO: 512 bytes"; some parts report more).
FIFO_SIZE_BYTES = 512
#: Temperature: TEMP_degC = (TEMP_OUT - RoomTemp_Offset) / 333.87 + 21 (datasheet 8.30).
TEMP_SENSITIVITY_LSB_PER_C = 333.87
TEMP_OFFSET_C = 21.0
#: AK09916 sensitivity: 0.15 uT/LSB (AK09916 datasheet table 5.x), range +-4912 uT.
MAG_UT_PER_LSB = 0.15

# --- register map (datasheet section 7) ----------------------------------------------------------
ICM20948_MAP = RegisterMap(
    chip="ICM-20948",
    bank_select="REG_BANK_SEL",
    registers=(
        # bank 0
        R("WHO_AM_I", 0x00, 0, reset=WHO_AM_I_VALUE, access="r"),
        R("USER_CTRL", 0x03, 0, (F("DMP_EN", 7), F("FIFO_EN", 6), F("I2C_MST_EN", 5),
                                  F("I2C_IF_DIS", 4), F("DMP_RST", 3), F("SRAM_RST", 2),
                                  F("I2C_MST_RST", 1))),
        R("LP_CONFIG", 0x05, 0, (F("I2C_MST_CYCLE", 6), F("ACCEL_CYCLE", 5),
                                  F("GYRO_CYCLE", 4)), reset=0x40),
        R("PWR_MGMT_1", 0x06, 0, (F("DEVICE_RESET", 7), F("SLEEP", 6), F("LP_EN", 5),
                                   F("TEMP_DIS", 3), F("CLKSEL", 0, 3)), reset=0x41),
        R("PWR_MGMT_2", 0x07, 0, (F("DISABLE_ACCEL", 3, 3), F("DISABLE_GYRO", 0, 3))),
        R("INT_PIN_CFG", 0x0F, 0, (F("INT1_ACTL", 7), F("INT1_OPEN", 6),
                                    F("INT1_LATCH_EN", 5), F("INT_ANYRD_2CLEAR", 4),
                                    F("ACTL_FSYNC", 3), F("FSYNC_INT_MODE_EN", 2),
                                    F("BYPASS_EN", 1))),
        R("INT_ENABLE", 0x10, 0),
        R("INT_ENABLE_1", 0x11, 0, (F("RAW_DATA_0_RDY_EN", 0),)),
        R("INT_ENABLE_2", 0x12, 0, (F("FIFO_OVERFLOW_EN", 0, 5),)),
        R("INT_ENABLE_3", 0x13, 0),
        R("I2C_MST_STATUS", 0x17, 0, (F("PASS_THROUGH", 7), F("I2C_SLV4_DONE", 6),
                                       F("I2C_LOST_ARB", 5), F("I2C_SLV4_NACK", 4),
                                       F("I2C_SLV3_NACK", 3), F("I2C_SLV2_NACK", 2),
                                       F("I2C_SLV1_NACK", 1), F("I2C_SLV0_NACK", 0)),
          access="rc"),
        R("INT_STATUS", 0x19, 0, access="rc"),
        R("INT_STATUS_1", 0x1A, 0, (F("RAW_DATA_0_RDY_INT", 0),), access="rc"),
        R("INT_STATUS_2", 0x1B, 0, (F("FIFO_OVERFLOW_INT", 0, 5),), access="rc"),
        R("INT_STATUS_3", 0x1C, 0, access="rc"),
        R("ACCEL_XOUT_H", 0x2D, 0, access="r"),
        R("GYRO_XOUT_H", 0x33, 0, access="r"),
        R("TEMP_OUT_H", 0x39, 0, access="r"),
        R("TEMP_OUT_L", 0x3A, 0, access="r"),
        R("EXT_SLV_SENS_DATA_00", 0x3B, 0, access="r"),
        R("FIFO_EN_1", 0x66, 0, (F("SLV_3_FIFO_EN", 3), F("SLV_2_FIFO_EN", 2),
                                  F("SLV_1_FIFO_EN", 1), F("SLV_0_FIFO_EN", 0))),
        R("FIFO_EN_2", 0x67, 0, (F("ACCEL_FIFO_EN", 4), F("GYRO_Z_FIFO_EN", 3),
                                  F("GYRO_Y_FIFO_EN", 2), F("GYRO_X_FIFO_EN", 1),
                                  F("TEMP_FIFO_EN", 0))),
        R("FIFO_RST", 0x68, 0, (F("FIFO_RESET", 0, 5),)),
        R("FIFO_MODE", 0x69, 0, (F("FIFO_MODE", 0, 5),)),
        R("FIFO_COUNTH", 0x70, 0, (F("FIFO_CNT_H", 0, 5),), access="r"),
        R("FIFO_COUNTL", 0x71, 0, access="r"),
        R("FIFO_R_W", 0x72, 0),
        R("DATA_RDY_STATUS", 0x74, 0, (F("WOF_STATUS", 7), F("RAW_DATA_RDY", 0, 4))),
        R("FIFO_CFG", 0x76, 0, (F("FIFO_CFG", 0),)),
        R("REG_BANK_SEL", 0x7F, 0, (F("USER_BANK", 4, 2),)),
        # bank 2
        R("GYRO_SMPLRT_DIV", 0x00, 2),
        R("GYRO_CONFIG_1", 0x01, 2, (F("GYRO_DLPFCFG", 3, 3), F("GYRO_FS_SEL", 1, 2),
                                      F("GYRO_FCHOICE", 0)), reset=0x01),
        R("GYRO_CONFIG_2", 0x02, 2, (F("XGYRO_CTEN", 5), F("YGYRO_CTEN", 4),
                                      F("ZGYRO_CTEN", 3), F("GYRO_AVGCFG", 0, 3))),
        R("ODR_ALIGN_EN", 0x09, 2, (F("ODR_ALIGN_EN", 0),)),
        R("ACCEL_SMPLRT_DIV_1", 0x10, 2, (F("ACCEL_SMPLRT_DIV_HI", 0, 4),)),
        R("ACCEL_SMPLRT_DIV_2", 0x11, 2),
        R("ACCEL_CONFIG", 0x14, 2, (F("ACCEL_DLPFCFG", 3, 3), F("ACCEL_FS_SEL", 1, 2),
                                     F("ACCEL_FCHOICE", 0)), reset=0x01),
        R("ACCEL_CONFIG_2", 0x15, 2, (F("AX_ST_EN_REG", 4), F("AY_ST_EN_REG", 3),
                                       F("AZ_ST_EN_REG", 2), F("DEC3_CFG", 0, 2))),
        # bank 3: the I2C master
        R("I2C_MST_ODR_CONFIG", 0x00, 3, (F("I2C_MST_ODR_CONFIG", 0, 4),)),
        R("I2C_MST_CTRL", 0x01, 3, (F("MULT_MST_EN", 7), F("I2C_MST_P_NSR", 4),
                                     F("I2C_MST_CLK", 0, 4))),
        R("I2C_MST_DELAY_CTRL", 0x02, 3, (F("DELAY_ES_SHADOW", 7), F("I2C_SLV4_DELAY_EN", 4),
                                           F("I2C_SLV3_DELAY_EN", 3), F("I2C_SLV2_DELAY_EN", 2),
                                           F("I2C_SLV1_DELAY_EN", 1),
                                           F("I2C_SLV0_DELAY_EN", 0))),
        R("I2C_SLV0_ADDR", 0x03, 3, (F("I2C_SLV0_RNW", 7), F("I2C_ID_0", 0, 7))),
        R("I2C_SLV0_REG", 0x04, 3),
        R("I2C_SLV0_CTRL", 0x05, 3, (F("I2C_SLV0_EN", 7), F("I2C_SLV0_BYTE_SW", 6),
                                      F("I2C_SLV0_REG_DIS", 5), F("I2C_SLV0_GRP", 4),
                                      F("I2C_SLV0_LENG", 0, 4))),
        R("I2C_SLV0_DO", 0x06, 3),
        R("I2C_SLV4_ADDR", 0x13, 3, (F("I2C_SLV4_RNW", 7), F("I2C_ID_4", 0, 7))),
        R("I2C_SLV4_REG", 0x14, 3),
        R("I2C_SLV4_CTRL", 0x15, 3, (F("I2C_SLV4_EN", 7), F("I2C_SLV4_INT_EN", 6),
                                      F("I2C_SLV4_REG_DIS", 5), F("I2C_SLV4_DLY", 0, 5))),
        R("I2C_SLV4_DO", 0x16, 3),
        R("I2C_SLV4_DI", 0x17, 3, access="r"),
    ),
)

# --- AK09916 (AK09916 datasheet section 9.3) ----------------------------------------------------
AK09916_MAP = RegisterMap(
    chip="AK09916",
    registers=(
        R("WIA1", 0x00, reset=0x48, access="r"),
        R("WIA2", 0x01, reset=AK09916_WIA2_VALUE, access="r"),
        R("ST1", 0x10, fields=(F("DOR", 1), F("DRDY", 0)), access="r"),
        R("HXL", 0x11, access="r"),
        R("TMPS", 0x17, access="r"),
        R("ST2", 0x18, fields=(F("HOFL", 3),), access="r"),
        R("CNTL2", 0x31, fields=(F("MODE", 0, 5),)),
        R("CNTL3", 0x32, fields=(F("SRST", 0),)),
    ),
)
#: AK09916 CNTL2.MODE codes (datasheet 9.4.3) -> continuous rate in Hz (0 = not continuous).
AK09916_MODES: dict[str, int] = {
    "power_down": 0, "single": 1, "cont_10hz": 2, "cont_20hz": 4, "cont_50hz": 6,
    "cont_100hz": 8, "self_test": 16,
}
AK09916_MODE_RATE_HZ: dict[int, float] = {2: 10.0, 4: 20.0, 6: 50.0, 8: 100.0}
#: Bytes slave 0 reads each sample: ST1, HXL..HZH, TMPS, ST2 (reading ST2 ends the read cycle).
MAG_BLOCK_LEN = 9

# --- range tables: field code and LSB-to-SI scale side by side (datasheet tables 1 and 2) -------
#: The "g" of datasheet sensitivities is standard gravity (not the local 9.81 of edge.types).
STANDARD_GRAVITY_MPS2 = 9.80665
_DPS = np.pi / 180.0
GYRO_RANGES = RangeTable("ICM-20948 gyro", "dps", "rad/s", (
    RangeOption(250.0, 0, 131.0, _DPS / 131.0),
    RangeOption(500.0, 1, 65.5, _DPS / 65.5),
    RangeOption(1000.0, 2, 32.8, _DPS / 32.8),
    RangeOption(2000.0, 3, 16.4, _DPS / 16.4),
))
ACCEL_RANGES = RangeTable("ICM-20948 accelerometer", "g", "m/s^2", (
    RangeOption(2.0, 0, 16384.0, STANDARD_GRAVITY_MPS2 / 16384.0),
    RangeOption(4.0, 1, 8192.0, STANDARD_GRAVITY_MPS2 / 8192.0),
    RangeOption(8.0, 2, 4096.0, STANDARD_GRAVITY_MPS2 / 4096.0),
    RangeOption(16.0, 3, 2048.0, STANDARD_GRAVITY_MPS2 / 2048.0),
))
#: DLPFCFG -> 3 dB bandwidth in Hz, with FCHOICE = 1 (datasheet tables 16 and 18).
GYRO_DLPF_3DB_HZ = {0: 196.6, 1: 151.8, 2: 119.5, 3: 51.2, 4: 23.9, 5: 11.6, 6: 5.7, 7: 361.4}
ACCEL_DLPF_3DB_HZ = {0: 246.0, 1: 246.0, 2: 111.4, 3: 50.4, 4: 23.9, 5: 11.5, 6: 5.7, 7: 473.0}

#: Timings. Datasheet: start-up from sleep 35 ms (gyro), register reset ~100 ms is what PX4 uses.
RESET_WAIT_S = 0.1
WAKE_WAIT_S = 0.05
MAG_RESET_WAIT_S = 0.01
SLV4_TIMEOUT_S = 0.05
#: Bytes per FIFO record in the layout this driver configures.
ACC_BYTES, GYRO_BYTES, TEMP_BYTES = 6, 6, 2


def odr_hz(divider: int) -> float:
    """Output data rate for a sample-rate divider: 1125 Hz / (1 + div)."""
    return BASE_RATE_HZ / (1 + divider)


def divider_for(odr: float) -> int:
    """The divider whose ODR is closest to ``odr`` Hz (raises DriverError outside 0.27..1125)."""
    div = round(BASE_RATE_HZ / odr - 1)
    if not 0 <= div <= 0xFF:
        raise DriverError(f"ICM-20948: ODR {odr:g} Hz is out of reach (1125/(1+0..255) Hz)")
    return div


@dataclass(frozen=True, slots=True)
class Icm20948Config:
    """Driver settings: ranges (g, dps), divider (ODR = 1125/(1+div) Hz), low-pass codes."""

    acc_fs_g: float = 8.0
    gyro_fs_dps: float = 2000.0
    divider: int = 4
    gyro_dlpfcfg: int = 3  # 51.2 Hz 3 dB, below the 112.5 Hz Nyquist of 225 Hz
    accel_dlpfcfg: int = 3  # 50.4 Hz
    mag: bool = True
    mag_mode: str = "cont_100hz"
    fifo: bool = True

    @property
    def odr_hz(self) -> float:
        return odr_hz(self.divider)

    @property
    def record_bytes(self) -> int:
        return ACC_BYTES + GYRO_BYTES + TEMP_BYTES + (MAG_BLOCK_LEN if self.mag else 0)


@dataclass(frozen=True)
class FifoBatch:
    """Records read from the FIFO in one go, oldest first; counts are int16 in the chip's axes
    except ``mag`` which is already rotated into the accel/gyro axes (see :func:`mag_to_body`)."""

    acc: NDArray[np.int16]  # (N, 3)
    gyro: NDArray[np.int16]  # (N, 3)
    temp_c: NDArray[np.float64]  # (N,) degC
    mag: NDArray[np.int16]  # (N, 3)
    flags: NDArray[np.uint8]  # (N,) SampleFlags
    overflow: bool
    bytes_read: int
    #: Host time right after the FIFO count was read (the ``mark`` callback), 0 if not asked.
    t_counted_ns: int = 0

    def __len__(self) -> int:
        return int(self.acc.shape[0])


def mag_to_body(hx: NDArray[np.int16]) -> NDArray[np.int16]:
    """AK09916 axes -> ICM-20948 accel/gyro axes: x same, y and z reversed (datasheet fig. 16
    "orientation of axes"; PX4 applies the same flip). The AK09916 range (+-32752) cannot
    overflow int16 on negation."""
    out = hx.astype(np.int32)
    out[:, 1] = -out[:, 1]
    out[:, 2] = -out[:, 2]
    return out.astype(np.int16)


def parse_fifo(data: bytes, mag: bool) -> FifoBatch:
    """Decode whole records (see the module docstring for the layout); a trailing partial
    record is ignored (the caller only asks for whole records)."""
    rec = ACC_BYTES + GYRO_BYTES + TEMP_BYTES + (MAG_BLOCK_LEN if mag else 0)
    n = len(data) // rec
    raw = np.frombuffer(data[: n * rec], dtype=np.uint8).reshape(n, rec)
    inertial = raw[:, :14].copy().view(">i2").reshape(n, 7).astype(np.int16)
    acc = inertial[:, 0:3]
    gyro = inertial[:, 3:6]
    temp = inertial[:, 6]
    flags = np.zeros(n, dtype=np.uint8)
    clip_a = np.any((acc == 32767) | (acc == -32768), axis=1)
    clip_g = np.any((gyro == 32767) | (gyro == -32768), axis=1)
    flags[clip_a] |= np.uint8(SampleFlags.ACC_CLIPPED)
    flags[clip_g] |= np.uint8(SampleFlags.GYRO_CLIPPED)
    if mag:
        st1 = raw[:, 14]
        hx = raw[:, 15:21].copy().view("<i2").reshape(n, 3).astype(np.int16)
        st2 = raw[:, 22]
        drdy = AK09916_MAP["ST1"].field("DRDY").mask
        hofl = AK09916_MAP["ST2"].field("HOFL").mask
        flags[(st1 & drdy) == 0] |= np.uint8(SampleFlags.MAG_STALE)
        flags[(st2 & hofl) != 0] |= np.uint8(SampleFlags.MAG_OVERFLOW)
        magc = mag_to_body(hx)
    else:
        magc = np.zeros((n, 3), dtype=np.int16)
        flags |= np.uint8(SampleFlags.MAG_STALE)
    return FifoBatch(acc, gyro, temp_c(temp), magc, flags, False, len(data))


def temp_c(raw: NDArray[np.int16] | int) -> NDArray[np.float64]:
    return np.asarray(raw, dtype=np.float64) / TEMP_SENSITIVITY_LSB_PER_C + TEMP_OFFSET_C


class Icm20948:
    """One ICM-20948 on an injected :class:`RegisterPort`.

    ``sleep`` is injected so tests against the emulator do not wait in real time. Errors:
    :class:`DeviceNotFound` (no answer), :class:`DeviceMismatch` (wrong WHO_AM_I / WIA2),
    :class:`DriverError` (a setting that did not stick, a magnetometer that does not answer).
    """

    chip = "ICM-20948"
    overflow_keeps_oldest = True  # snapshot FIFO mode

    def __init__(
        self,
        port: RegisterPort,
        config: Icm20948Config | None = None,
        *,
        sleep: Callable[[float], None] = time.sleep,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.port = port
        self.config = config or Icm20948Config()
        self.dev = RegisterDevice(port, ICM20948_MAP)
        self._sleep = sleep
        self._clock = clock
        self.acc_range = ACCEL_RANGES.option(self.config.acc_fs_g)
        self.gyro_range = GYRO_RANGES.option(self.config.gyro_fs_dps)
        if self.config.mag_mode not in AK09916_MODES:
            raise DriverError(f"unknown AK09916 mode {self.config.mag_mode!r}; "
                              f"accepted: {', '.join(AK09916_MODES)}")

    @property
    def where(self) -> str:
        return self.port.where

    # -- probing
    def probe(self) -> int:
        """Read WHO_AM_I and return it; raises DeviceNotFound / DeviceMismatch naming the bus,
        the address, the value read and the value expected."""
        try:
            with self.dev.transaction():
                self.dev.forget_bank()
                value = self.dev.read("WHO_AM_I")
        except OSError as exc:
            raise DeviceNotFound(
                f"{self.chip} at {self.where}: no answer ({exc}); check wiring, power, the "
                f"address (AD0 low = 0x68, high = 0x69) and the multiplexer channel"
            ) from exc
        if value != WHO_AM_I_VALUE:
            raise DeviceMismatch(
                f"{self.chip} at {self.where}: WHO_AM_I read {value:#04x}, expected "
                f"{WHO_AM_I_VALUE:#04x}; another chip answers at this address"
            )
        return value

    # -- initialisation
    def init(self) -> ImuScales:
        """Probe, reset and configure (see the module docstring); returns the scales."""
        self.probe()
        cfg = self.config
        # No transaction around the whole set-up: it sleeps (reset, wake-up, magnetometer), and
        # holding the bus that long would starve the other nodes' FIFO reads. Every access
        # selects the mux channel itself, so the steps may interleave with other chips'.
        try:
            self._reset_and_wake()
            self._configure_sensors()
            if cfg.mag:
                self._configure_mag()
            if cfg.fifo:
                self._configure_fifo()
        except OSError as exc:
            raise DriverError(
                f"{self.chip} at {self.where}: bus error during set-up: {exc}") from exc
        return self.scales

    @property
    def scales(self) -> ImuScales:
        return ImuScales(
            chip="icm20948",
            acc_fs_g=self.acc_range.full_scale,
            gyro_fs_dps=self.gyro_range.full_scale,
            acc_mps2_per_lsb=self.acc_range.si_per_lsb,
            gyro_rps_per_lsb=self.gyro_range.si_per_lsb,
            mag_ut_per_lsb=MAG_UT_PER_LSB,
            odr_hz=self.config.odr_hz,
        )

    def _reset_and_wake(self) -> None:
        d = self.dev
        d.write("PWR_MGMT_1", DEVICE_RESET=1)
        self._sleep(RESET_WAIT_S)
        d.forget_bank()  # the reset returned REG_BANK_SEL to bank 0
        d.write("PWR_MGMT_1", SLEEP=0, CLKSEL=1)
        self._sleep(WAKE_WAIT_S)
        d.write("PWR_MGMT_2", DISABLE_ACCEL=0, DISABLE_GYRO=0)
        # Bypass off: the magnetometer must stay behind this chip's own I2C master.
        d.write("INT_PIN_CFG", BYPASS_EN=0)
        d.write("USER_CTRL")  # everything off while configuring

    def _configure_sensors(self) -> None:
        d, cfg = self.dev, self.config
        if not 0 <= cfg.divider <= 0xFF:
            raise DriverError(f"{self.chip}: divider {cfg.divider} is not 0..255")
        d.write("ODR_ALIGN_EN", ODR_ALIGN_EN=1)
        d.write_raw("GYRO_SMPLRT_DIV", cfg.divider)
        d.write("ACCEL_SMPLRT_DIV_1", ACCEL_SMPLRT_DIV_HI=(cfg.divider >> 8) & 0x0F)
        d.write_raw("ACCEL_SMPLRT_DIV_2", cfg.divider & 0xFF)
        gyro = d.write("GYRO_CONFIG_1", GYRO_DLPFCFG=cfg.gyro_dlpfcfg,
                       GYRO_FS_SEL=self.gyro_range.code, GYRO_FCHOICE=1)
        acc = d.write("ACCEL_CONFIG", ACCEL_DLPFCFG=cfg.accel_dlpfcfg,
                      ACCEL_FS_SEL=self.acc_range.code, ACCEL_FCHOICE=1)
        for name, want in (("GYRO_CONFIG_1", gyro), ("ACCEL_CONFIG", acc),
                           ("GYRO_SMPLRT_DIV", cfg.divider)):
            got = d.read(name)
            if got != want:
                raise DriverError(
                    f"{self.chip} at {self.where}: {name} read back {got:#04x} after writing "
                    f"{want:#04x}; the chip did not take the setting (is it asleep?)"
                )

    def _configure_mag(self) -> None:
        d = self.dev
        # I2C_MST_CLK = 7 -> 345.6 kHz, the datasheet's recommendation for a 400 kHz slave;
        # P_NSR: stop between slave reads (the AK09916 wants a stop after ST2).
        d.write("I2C_MST_CTRL", I2C_MST_P_NSR=1, I2C_MST_CLK=7)
        d.write("I2C_MST_DELAY_CTRL", DELAY_ES_SHADOW=1)
        d.write("USER_CTRL", I2C_MST_EN=1)
        self._sleep(0.01)
        wia2 = self.mag_read_reg("WIA2")
        if wia2 != AK09916_WIA2_VALUE:
            raise DeviceMismatch(
                f"AK09916 behind the {self.chip} at {self.where} (its I2C master, slave address "
                f"{AK09916_ADDR:#04x}): WIA2 read {wia2:#04x}, expected "
                f"{AK09916_WIA2_VALUE:#04x}"
            )
        self.mag_write_reg("CNTL3", AK09916_MAP["CNTL3"].pack(SRST=1))
        self._sleep(MAG_RESET_WAIT_S)
        mode = AK09916_MODES[self.config.mag_mode]
        self.mag_write_reg("CNTL2", AK09916_MAP["CNTL2"].pack(MODE=mode))
        got = self.mag_read_reg("CNTL2")
        if got != mode:
            raise DriverError(f"AK09916 behind {self.where}: CNTL2 read back {got:#04x}, "
                              f"expected mode {mode:#04x}")
        # Slave 0: read ST1..ST2 every sample into EXT_SLV_SENS_DATA_00.
        d.write("I2C_SLV0_ADDR", I2C_SLV0_RNW=1, I2C_ID_0=AK09916_ADDR)
        d.write_raw("I2C_SLV0_REG", AK09916_MAP["ST1"].addr)
        d.write("I2C_SLV0_CTRL", I2C_SLV0_EN=1, I2C_SLV0_LENG=MAG_BLOCK_LEN)

    def _slv4(self, rnw: int, reg: int, value: int = 0) -> int:
        d = self.dev
        d.write("I2C_SLV4_ADDR", I2C_SLV4_RNW=rnw, I2C_ID_4=AK09916_ADDR)
        d.write_raw("I2C_SLV4_REG", reg)
        if not rnw:
            d.write_raw("I2C_SLV4_DO", value)
        d.write("I2C_SLV4_CTRL", I2C_SLV4_EN=1)
        deadline = self._clock() + SLV4_TIMEOUT_S
        while True:
            status = ICM20948_MAP["I2C_MST_STATUS"].unpack(d.read("I2C_MST_STATUS"))
            if status["I2C_SLV4_NACK"]:
                raise DeviceNotFound(
                    f"AK09916 behind the {self.chip} at {self.where}: no acknowledge at "
                    f"{AK09916_ADDR:#04x} on the chip's auxiliary bus"
                )
            if status["I2C_SLV4_DONE"]:
                break
            if self._clock() > deadline:
                raise DriverError(f"{self.chip} at {self.where}: I2C master transfer to the "
                                  f"AK09916 did not finish within {SLV4_TIMEOUT_S * 1e3:.0f} ms")
            self._sleep(0.001)
        return d.read("I2C_SLV4_DI") if rnw else value

    def mag_read_reg(self, name: str) -> int:
        """One AK09916 register through slave 4 (one-shot transfer)."""
        return self._slv4(1, AK09916_MAP[name].addr)

    def mag_write_reg(self, name: str, value: int) -> None:
        self._slv4(0, AK09916_MAP[name].addr, value)

    def _configure_fifo(self) -> None:
        d, cfg = self.dev, self.config
        d.write("FIFO_EN_2", ACCEL_FIFO_EN=1, GYRO_Z_FIFO_EN=1, GYRO_Y_FIFO_EN=1,
                GYRO_X_FIFO_EN=1, TEMP_FIFO_EN=1)
        d.write("FIFO_EN_1", SLV_0_FIFO_EN=1 if cfg.mag else 0)
        d.write("FIFO_MODE", FIFO_MODE=0x1F)  # snapshot: stop writing when full
        self.reset_fifo()
        d.write("USER_CTRL", FIFO_EN=1, I2C_MST_EN=1 if cfg.mag else 0)

    def reset_fifo(self) -> None:
        with self.dev.transaction():
            self.dev.write("FIFO_RST", FIFO_RESET=0x1F)  # assert, then release (datasheet 8.50)
            self.dev.write("FIFO_RST", FIFO_RESET=0)

    # -- reading
    def fifo_count(self) -> int:
        hi, lo = self.dev.read_block("FIFO_COUNTH", 2)
        return ((hi & ICM20948_MAP["FIFO_COUNTH"].field("FIFO_CNT_H").mask) << 8) | lo

    def read_fifo(self, max_records: int | None = None,
                  mark: Callable[[], int] | None = None) -> FifoBatch:
        """Every whole record in the FIFO (at most ``max_records``); on overflow the records
        are returned, ``overflow`` is set and the FIFO is reset. ``mark()`` (a host clock) is
        called right after the count is read, for the timestamps. Raises DriverError on bus
        errors."""
        rec = self.config.record_bytes
        try:
            with self.dev.transaction():
                overflow = self.dev.read_field("INT_STATUS_2", "FIFO_OVERFLOW_INT") != 0
                count = self.fifo_count()
                t_counted = mark() if mark is not None else 0
                n = count // rec
                if max_records is not None:
                    n = min(n, max_records)
                data = self.dev.read_block("FIFO_R_W", n * rec) if n else b""
                if overflow:
                    self.reset_fifo()
        except OSError as exc:
            raise DriverError(f"{self.chip} at {self.where}: FIFO read failed: {exc}") from exc
        batch = parse_fifo(data, self.config.mag)
        if overflow and len(batch):
            batch.flags[-1] |= np.uint8(SampleFlags.FIFO_OVERFLOW)
        return FifoBatch(batch.acc, batch.gyro, batch.temp_c, batch.mag, batch.flags,
                         overflow, len(data), t_counted)

    def read_registers(self) -> FifoBatch:
        """One sample from the data registers (no FIFO), for probing and for FIFO-less use."""
        n = ACC_BYTES + GYRO_BYTES + TEMP_BYTES + (MAG_BLOCK_LEN if self.config.mag else 0)
        with self.dev.transaction():
            data = self.dev.read_block("ACCEL_XOUT_H", n)
        batch = parse_fifo(data, self.config.mag)
        return batch

    def close(self) -> None:
        """Put the chip to sleep (best effort: bus errors are ignored at close)."""
        try:
            with self.dev.transaction():
                self.dev.write("USER_CTRL")
                self.dev.write("PWR_MGMT_1", SLEEP=1, CLKSEL=1)
        except OSError:
            pass
