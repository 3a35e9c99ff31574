"""ST LSM6DSO (accelerometer + gyroscope) with an ST LIS3MDL magnetometer: the second chip family.

Why this pair and not the ICM-42688-P with an external magnetometer
    The ICM-20948 is end-of-life and neither successor has a magnetometer on the die, so the
    choice is between two 6-axis parts each paired with a separate magnetometer. We chose the
    LSM6DSO + LIS3MDL because:

    * the pair ships on one board from more than one maker (e.g. Adafruit 4517, the
      LSM6DSOX + LIS3MDL 9-DoF FeatherWing/Stemma board), so a node is still one module;
    * the LSM6DSO's FIFO is tagged: every 7-byte word starts with a TAG byte naming the sensor,
      so the host re-synchronises after an overflow by construction, whereas an untagged FIFO
      (ICM-20948, and ICM-42688-P packets after a partial read) has to be reset and restarted;
    * the LIS3MDL sits at 0x1C/0x1E, so it does not collide with anything else behind one mux
      channel, needs no bypass or auxiliary-master set-up, and keeps its own ODR (80 Hz here);
    * a second source inside ST: the industrial ISM330 parts share the LSM6DSO's register map
      and FIFO, and ST's longevity commitment covers its industrial range (check the current
      list when ordering); ranges (+-2..16 g, +-250..2000 dps) and ODRs (104/208/416 Hz) match
      what the ICM-20948 nodes used, so calibration and fusion settings carry over.

    The ICM-42688-P has the lower gyro noise (2.8 vs 3.8 mdps/sqrt(Hz)) and would have been the
    pick if noise were the limit; at 25 fps camera correction it is not.

Written from the LSM6DSO datasheet (DS12140: register map section 8, FIFO section 9 and the
TAG table, sensitivities table 2) and the LIS3MDL datasheet (DocID024204: registers section 7,
sensitivity table 2). The FIFO is drained with one burst from FIFO_DATA_OUT_TAG (0x78): the
register address rolls back from 0x7E to 0x78, so N words are one N*7-byte read (the Linux
st_lsm6dsx driver reads the tagged FIFO the same way). The LIS3MDL auto-increments over I2C
only when bit 7 of the sub-address is set (LIS3MDL datasheet 5.1.1).

Magnetometer time: the LIS3MDL is read once per FIFO drain and its value attached to every
record of that batch; all but the newest carry MAG_STALE, and all do when STATUS_REG.ZYXDA shows
no new data. ``mag_axes`` maps the LIS3MDL axes onto the LSM6DSO axes for the board in use
(identity by default; check the board's silk screen).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.errors import DeviceMismatch, DeviceNotFound, DriverError
from drivers.imu.icm20948 import STANDARD_GRAVITY_MPS2, FifoBatch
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

LSM6DSO_ADDRESSES = (0x6A, 0x6B)  # SDO/SA0 low / high
LSM6DSO_WHO_AM_I = 0x6C
LIS3MDL_ADDRESSES = (0x1C, 0x1E)
LIS3MDL_WHO_AM_I = 0x3D
FIFO_WORD_BYTES = 7
#: FIFO depth in words (3 kbyte of 6-byte data words, datasheet 9.0).
FIFO_WORDS = 512
#: TAG_SENSOR codes (datasheet table 9.x "FIFO tag").
TAG_GYRO, TAG_ACCEL, TAG_TEMP, TAG_TIMESTAMP = 0x01, 0x02, 0x03, 0x04
#: OUT_TEMP: 256 LSB/degC, 0 at 25 degC (datasheet table 4).
TEMP_LSB_PER_C = 256.0
TEMP_ZERO_C = 25.0
#: Auto-increment flag of a LIS3MDL sub-address over I2C.
LIS3MDL_AUTO_INC = 0x80

LSM6DSO_MAP = RegisterMap(
    chip="LSM6DSO",
    registers=(
        R("FUNC_CFG_ACCESS", 0x01, fields=(F("FUNC_CFG_ACCESS", 7), F("SHUB_REG_ACCESS", 6))),
        R("FIFO_CTRL1", 0x07),
        R("FIFO_CTRL2", 0x08, fields=(F("STOP_ON_WTM", 7), F("WTM8", 0))),
        R("FIFO_CTRL3", 0x09, fields=(F("BDR_GY", 4, 4), F("BDR_XL", 0, 4))),
        R("FIFO_CTRL4", 0x0A, fields=(F("DEC_TS_BATCH", 6, 2), F("ODR_T_BATCH", 4, 2),
                                       F("FIFO_MODE", 0, 3))),
        R("WHO_AM_I", 0x0F, reset=LSM6DSO_WHO_AM_I, access="r"),
        R("CTRL1_XL", 0x10, fields=(F("ODR_XL", 4, 4), F("FS_XL", 2, 2), F("LPF2_XL_EN", 1))),
        R("CTRL2_G", 0x11, fields=(F("ODR_G", 4, 4), F("FS_G", 2, 2), F("FS_125", 1))),
        R("CTRL3_C", 0x12, fields=(F("BOOT", 7), F("BDU", 6), F("H_LACTIVE", 5), F("PP_OD", 4),
                                    F("SIM", 3), F("IF_INC", 2), F("SW_RESET", 0)), reset=0x04),
        R("CTRL10_C", 0x19, fields=(F("TIMESTAMP_EN", 5),)),
        R("STATUS_REG", 0x1E, fields=(F("TDA", 2), F("GDA", 1), F("XLDA", 0)), access="r"),
        R("OUT_TEMP_L", 0x20, access="r"),
        R("OUTX_L_G", 0x22, access="r"),
        R("OUTX_L_A", 0x28, access="r"),
        R("FIFO_STATUS1", 0x3A, access="r"),
        R("FIFO_STATUS2", 0x3B, fields=(F("FIFO_WTM_IA", 7), F("FIFO_OVR_IA", 6),
                                         F("FIFO_FULL_IA", 5), F("COUNTER_BDR_IA", 4),
                                         F("FIFO_OVR_LATCHED", 3), F("DIFF_FIFO_H", 0, 2)),
          access="r"),
        R("FIFO_DATA_OUT_TAG", 0x78, fields=(F("TAG_SENSOR", 3, 5), F("TAG_CNT", 1, 2),
                                              F("TAG_PARITY", 0)), access="r"),
    ),
)
LIS3MDL_MAP = RegisterMap(
    chip="LIS3MDL",
    registers=(
        R("WHO_AM_I", 0x0F, reset=LIS3MDL_WHO_AM_I, access="r"),
        R("CTRL_REG1", 0x20, fields=(F("TEMP_EN", 7), F("OM", 5, 2), F("DO", 2, 3),
                                      F("FAST_ODR", 1), F("ST", 0)), reset=0x10),
        R("CTRL_REG2", 0x21, fields=(F("FS", 5, 2), F("REBOOT", 3), F("SOFT_RST", 2))),
        R("CTRL_REG3", 0x22, fields=(F("LP", 5), F("SIM", 2), F("MD", 0, 2)), reset=0x03),
        R("CTRL_REG4", 0x23, fields=(F("OMZ", 2, 2), F("BLE", 1))),
        R("CTRL_REG5", 0x24, fields=(F("FAST_READ", 7), F("BDU", 6))),
        R("STATUS_REG", 0x27, fields=(F("ZYXOR", 7), F("ZYXDA", 3)), access="r"),
        R("OUT_X_L", 0x28, access="r"),
        R("TEMP_OUT_L", 0x2E, access="r"),
    ),
)

#: ODR_XL / ODR_G / BDR codes -> Hz (datasheet tables 52 and 55; the same grid for the FIFO).
ODR_CODES: dict[int, float] = {1: 12.5, 2: 26.0, 3: 52.0, 4: 104.0, 5: 208.0, 6: 416.0,
                               7: 833.0, 8: 1666.0, 9: 3332.0, 10: 6664.0}
#: LIS3MDL CTRL_REG1.DO codes -> Hz.
LIS3MDL_DO_HZ: dict[int, float] = {0: 0.625, 1: 1.25, 2: 2.5, 3: 5.0, 4: 10.0, 5: 20.0,
                                   6: 40.0, 7: 80.0}
_G = STANDARD_GRAVITY_MPS2 * 1e-3  # mg -> m/s^2
_MDPS = np.pi / 180.0 * 1e-3
ACCEL_RANGES = RangeTable("LSM6DSO accelerometer", "g", "m/s^2", (
    RangeOption(2.0, 0, 1 / 0.061e-3, 0.061 * _G),
    RangeOption(4.0, 2, 1 / 0.122e-3, 0.122 * _G),
    RangeOption(8.0, 3, 1 / 0.244e-3, 0.244 * _G),
    RangeOption(16.0, 1, 1 / 0.488e-3, 0.488 * _G),
))
GYRO_RANGES = RangeTable("LSM6DSO gyro", "dps", "rad/s", (
    RangeOption(250.0, 0, 1 / 8.75e-3, 8.75 * _MDPS),
    RangeOption(500.0, 1, 1 / 17.5e-3, 17.5 * _MDPS),
    RangeOption(1000.0, 2, 1 / 35e-3, 35.0 * _MDPS),
    RangeOption(2000.0, 3, 1 / 70e-3, 70.0 * _MDPS),
))
MAG_RANGES = RangeTable("LIS3MDL", "gauss", "uT", (
    RangeOption(4.0, 0, 6842.0, 100.0 / 6842.0),
    RangeOption(8.0, 1, 3421.0, 100.0 / 3421.0),
    RangeOption(12.0, 2, 2281.0, 100.0 / 2281.0),
    RangeOption(16.0, 3, 1711.0, 100.0 / 1711.0),
))


def odr_code(odr_hz: float) -> int:
    """The ODR code nearest ``odr_hz`` (raises DriverError beyond 12.5..6664 Hz)."""
    if not 10.0 <= odr_hz <= 7000.0:
        raise DriverError(f"LSM6DSO: ODR {odr_hz:g} Hz unsupported (12.5..6664 Hz)")
    return min(ODR_CODES, key=lambda c: abs(ODR_CODES[c] - odr_hz))


@dataclass(frozen=True, slots=True)
class Lsm6dsoConfig:
    """Ranges in g / dps / gauss, ODR in Hz (nearest of 104, 208, 416, ...)."""

    acc_fs_g: float = 8.0
    gyro_fs_dps: float = 2000.0
    odr_hz: float = 208.0
    mag_fs_gauss: float = 4.0
    mag_do: int = 7  # 80 Hz
    mag_axes: tuple[tuple[int, int], tuple[int, int], tuple[int, int]] = ((0, 1), (1, 1), (2, 1))


def parse_tagged_fifo(data: bytes) -> tuple[np.ndarray, np.ndarray, int]:
    """Tagged words -> (acc (N,3), gyro (N,3), unknown-tag count). A gyro and an accel word with
    the same TAG_CNT form one sample; a sample missing one of the two is dropped."""
    n = len(data) // FIFO_WORD_BYTES
    raw = np.frombuffer(data[: n * FIFO_WORD_BYTES], dtype=np.uint8).reshape(n, FIFO_WORD_BYTES)
    tags = raw[:, 0] >> 3
    cnts = (raw[:, 0] >> 1) & 0x03
    xyz = raw[:, 1:].copy().view("<i2").reshape(n, 3).astype(np.int16)
    acc: list[np.ndarray] = []
    gyro: list[np.ndarray] = []
    slot: dict[int, np.ndarray] = {}
    slot_cnt = -1
    unknown = 0
    for i in range(n):
        if cnts[i] != slot_cnt:
            slot, slot_cnt = {}, int(cnts[i])
        tag = int(tags[i])
        if tag in (TAG_GYRO, TAG_ACCEL):
            slot[tag] = xyz[i]
            if TAG_GYRO in slot and TAG_ACCEL in slot:
                gyro.append(slot.pop(TAG_GYRO))
                acc.append(slot.pop(TAG_ACCEL))
        elif tag not in (TAG_TEMP, TAG_TIMESTAMP):
            unknown += 1
    a = np.array(acc, dtype=np.int16).reshape(-1, 3)
    g = np.array(gyro, dtype=np.int16).reshape(-1, 3)
    return a, g, unknown


class Lsm6dsoLis3mdl:
    """An LSM6DSO and a LIS3MDL on injected ports (usually the same bus and mux channel).

    Errors as for :class:`drivers.imu.icm20948.Icm20948`: DeviceNotFound, DeviceMismatch
    (naming bus, address, value read, expected), DriverError.
    """

    chip = "LSM6DSO+LIS3MDL"
    overflow_keeps_oldest = False  # continuous FIFO mode overwrites the oldest words

    def __init__(self, port: RegisterPort, mag_port: RegisterPort | None,
                 config: Lsm6dsoConfig | None = None, *,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.port = port
        self.mag_port = mag_port
        self.config = config or Lsm6dsoConfig()
        self.dev = RegisterDevice(port, LSM6DSO_MAP)
        self.mag = RegisterDevice(mag_port, LIS3MDL_MAP) if mag_port is not None else None
        self._sleep = sleep
        self.acc_range = ACCEL_RANGES.option(self.config.acc_fs_g)
        self.gyro_range = GYRO_RANGES.option(self.config.gyro_fs_dps)
        self.mag_range = MAG_RANGES.option(self.config.mag_fs_gauss)
        self.odr_code = odr_code(self.config.odr_hz)
        self._last_mag = np.zeros(3, dtype=np.int16)

    @property
    def where(self) -> str:
        return self.port.where

    def _who(self, dev: RegisterDevice, port: RegisterPort, name: str, expected: int) -> int:
        try:
            with dev.transaction():
                value = dev.read("WHO_AM_I")
        except OSError as exc:
            raise DeviceNotFound(f"{name} at {port.where}: no answer ({exc}); check wiring, "
                                 f"power, the address pin and the multiplexer channel") from exc
        if value != expected:
            raise DeviceMismatch(f"{name} at {port.where}: WHO_AM_I read {value:#04x}, expected "
                                 f"{expected:#04x}; another chip answers at this address")
        return value

    def probe(self) -> int:
        value = self._who(self.dev, self.port, "LSM6DSO", LSM6DSO_WHO_AM_I)
        if self.mag is not None and self.mag_port is not None:
            self._who(self.mag, self.mag_port, "LIS3MDL", LIS3MDL_WHO_AM_I)
        return value

    @property
    def scales(self) -> ImuScales:
        return ImuScales(
            chip="lsm6dso", acc_fs_g=self.acc_range.full_scale,
            gyro_fs_dps=self.gyro_range.full_scale,
            acc_mps2_per_lsb=self.acc_range.si_per_lsb,
            gyro_rps_per_lsb=self.gyro_range.si_per_lsb,
            mag_ut_per_lsb=self.mag_range.si_per_lsb, odr_hz=ODR_CODES[self.odr_code],
        )

    def init(self) -> ImuScales:
        self.probe()
        d = self.dev
        try:
            d.write("CTRL3_C", SW_RESET=1, IF_INC=1)
            for _ in range(50):  # SW_RESET clears itself within ~50 us (datasheet 9.14)
                self._sleep(0.001)
                if not d.read_field("CTRL3_C", "SW_RESET"):
                    break
            else:
                raise DriverError(f"LSM6DSO at {self.where}: software reset never finished")
            d.write("CTRL3_C", BDU=1, IF_INC=1)
            xl = d.write("CTRL1_XL", ODR_XL=self.odr_code, FS_XL=self.acc_range.code)
            g = d.write("CTRL2_G", ODR_G=self.odr_code, FS_G=self.gyro_range.code)
            for name, want in (("CTRL1_XL", xl), ("CTRL2_G", g)):
                got = d.read(name)
                if got != want:
                    raise DriverError(f"LSM6DSO at {self.where}: {name} read back "
                                      f"{got:#04x} after writing {want:#04x}")
            d.write("FIFO_CTRL3", BDR_GY=self.odr_code, BDR_XL=self.odr_code)
            d.write("FIFO_CTRL4", FIFO_MODE=0)  # bypass: empties the FIFO
            d.write("FIFO_CTRL4", FIFO_MODE=6)  # continuous: overwrite the oldest
            if self.mag is not None:
                self._init_mag()
        except OSError as exc:
            raise DriverError(f"{self.chip} at {self.where}: bus error during set-up: "
                              f"{exc}") from exc
        return self.scales

    def _init_mag(self) -> None:
        m = self.mag
        assert m is not None
        m.write("CTRL_REG2", SOFT_RST=1)
        self._sleep(0.001)
        with m.transaction():
            m.write("CTRL_REG1", OM=3, DO=self.config.mag_do)  # ultra-high-performance x/y
            m.write("CTRL_REG2", FS=self.mag_range.code)
            m.write("CTRL_REG4", OMZ=3)
            m.write("CTRL_REG5", BDU=1)
            m.write("CTRL_REG3", MD=0)  # continuous conversion

    def _read_mag(self) -> tuple[np.ndarray, bool]:
        assert self.mag is not None and self.mag_port is not None
        with self.mag.transaction():
            data = self.mag_port.read_block(LIS3MDL_MAP["STATUS_REG"].addr | LIS3MDL_AUTO_INC, 7)
        fresh = bool(data[0] & LIS3MDL_MAP["STATUS_REG"].field("ZYXDA").mask)
        raw = np.frombuffer(data[1:7], dtype="<i2").astype(np.int32)
        out = np.zeros(3, dtype=np.int32)
        for i, (src, sign) in enumerate(self.config.mag_axes):
            out[i] = sign * raw[src]
        return np.clip(out, -32768, 32767).astype(np.int16), fresh

    def read_fifo(self, max_records: int | None = None,
                  mark: Callable[[], int] | None = None) -> FifoBatch:
        d = self.dev
        try:
            with d.transaction():
                st = d.read_block("FIFO_STATUS1", 2)
                t_counted = mark() if mark is not None else 0
                status2 = LSM6DSO_MAP["FIFO_STATUS2"].unpack(st[1])
                words = st[0] | (status2["DIFF_FIFO_H"] << 8)
                if max_records is not None:
                    words = min(words, 2 * max_records)
                data = d.read_block("FIFO_DATA_OUT_TAG", words * FIFO_WORD_BYTES) if words else b""
                t_raw = d.read_block("OUT_TEMP_L", 2)
                mag, fresh = self._read_mag() if self.mag is not None else (self._last_mag, False)
        except OSError as exc:
            raise DriverError(f"{self.chip} at {self.where}: FIFO read failed: {exc}") from exc
        acc, gyro, _ = parse_tagged_fifo(data)
        n = acc.shape[0]
        overflow = bool(status2["FIFO_OVR_LATCHED"])
        flags = np.full(n, np.uint8(SampleFlags.MAG_STALE), dtype=np.uint8)
        if n and fresh:
            flags[-1] = 0
        for arr, flag in ((acc, SampleFlags.ACC_CLIPPED), (gyro, SampleFlags.GYRO_CLIPPED)):
            flags[np.any((arr == 32767) | (arr == -32768), axis=1)] |= np.uint8(flag)
        if overflow and n:
            flags[0] |= np.uint8(SampleFlags.FIFO_OVERFLOW)  # continuous mode lost the oldest
        self._last_mag = mag
        temp = int.from_bytes(t_raw, "little", signed=True) / TEMP_LSB_PER_C + TEMP_ZERO_C
        return FifoBatch(acc, gyro, np.full(n, temp), np.tile(mag, (n, 1)), flags, overflow,
                         len(data), t_counted)

    def close(self) -> None:
        try:
            with self.dev.transaction():
                self.dev.write("CTRL1_XL")  # power down
                self.dev.write("CTRL2_G")
                if self.mag is not None:
                    self.mag.write("CTRL_REG3", MD=3)
        except OSError:
            pass
