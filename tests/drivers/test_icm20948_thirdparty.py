"""The emulator checked by code nobody here wrote: the PyPI ``icm20948`` library (pimoroni) runs
unchanged against drivers.sim.fake_i2c, and agrees with our driver on the same chip."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.imu import icm20948 as icm
from drivers.imu.i2c import SmbusPort
from drivers.sim.fake_i2c import FakeIcm20948, FakeSMBus, SyntheticSource, make_icm_rig

icm20948_lib = pytest.importorskip("icm20948", reason="the test extra installs icm20948")

SOURCE = SyntheticSource(yaw_rate_rps=0.7, mag_ut=(18.0, -6.0, -41.0), temp_c=27.5)


def _lib_on_channel(channel: int = 2):
    bus, mux, chips = make_icm_rig(5, sources=[SOURCE] * 5)
    bus.write_byte(0x70, 1 << channel)  # the library knows nothing of the switch
    return bus, chips, icm20948_lib.ICM20948(i2c_addr=0x68, i2c_bus=bus)


def test_library_initialises_and_reads_what_the_source_says() -> None:
    bus, chips, imu = _lib_on_channel()
    ax, ay, az, gx, gy, gz = imu.read_accelerometer_gyro_data()
    # the library configures +-16 g and +-250 dps: 1 LSB = 1/2048 g and 1/131 dps
    assert (ax, ay) == (0.0, 0.0) and az == pytest.approx(1.0, abs=1 / 2048)
    assert (gx, gy) == (0.0, 0.0) and gz == pytest.approx(np.degrees(0.7), abs=1 / 131)
    mx, my, mz = imu.read_magnetometer_data()
    # single-measurement mode through slave 0; the library reports the AK09916's own axes,
    # which are the accel axes with y and z reversed
    b = np.hypot(mx, my)
    assert b == pytest.approx(np.hypot(18.0, 6.0), abs=0.3)
    assert mz == pytest.approx(41.0, abs=0.15)
    # The datasheet leaves RoomTemp_Offset unspecified; the library subtracts 21 LSB, we take 0,
    # so the two readings differ by exactly 21 / 333.87 degC (0.063 degC).
    assert imu.read_temperature() == pytest.approx(27.5 - 21 / 333.87, abs=0.005)
    # its writes landed where our register map says they should (bank 2 ACCEL_CONFIG FS = 16 g)
    chip = chips[2]
    acc_cfg = icm.ICM20948_MAP["ACCEL_CONFIG"].unpack(chip.banks[2][0x14])
    gyro_cfg = icm.ICM20948_MAP["GYRO_CONFIG_1"].unpack(chip.banks[2][0x01])
    assert icm.ACCEL_RANGES.by_code(acc_cfg["ACCEL_FS_SEL"]).full_scale == 16.0
    assert icm.GYRO_RANGES.by_code(gyro_cfg["GYRO_FS_SEL"]).full_scale == 250.0
    assert chip.banks[2][0x00] == 10  # set_gyro_sample_rate(100): int(1125/100 - 1)
    assert chip.ak is not None and chip.ak.measurements >= 1
    assert all(c.samples == 0 for i, c in enumerate(chips) if i != 2)  # others never woke


def test_library_rejects_a_wrong_chip_like_on_hardware() -> None:
    bus = FakeSMBus({0x68: FakeIcm20948(SOURCE, who_am_i=0x71)})  # an MPU-9250's ID
    with pytest.raises(RuntimeError, match="Unable to find ICM20948"):
        icm20948_lib.ICM20948(i2c_addr=0x68, i2c_bus=bus)


def test_library_and_our_driver_read_the_same_registers() -> None:
    bus, chips, imu = _lib_on_channel(1)
    port = SmbusPort(bus, 0x68, where="fake bus 0x68", lock_id="thirdparty")
    ours = icm.Icm20948(port, icm.Icm20948Config(acc_fs_g=16.0, gyro_fs_dps=250.0, mag=False))
    ours.dev.forget_bank()
    mine = ours.read_registers()
    lib = imu.read_accelerometer_gyro_data()
    ours.dev.forget_bank()
    again = ours.read_registers()
    assert np.array_equal(mine.acc, again.acc)  # constant source: both reads see the same
    np.testing.assert_allclose(np.asarray(lib[:3]), mine.acc[0] / 2048.0)
    np.testing.assert_allclose(np.asarray(lib[3:]), mine.gyro[0] / 131.0)


def test_bypass_mode_makes_the_five_magnetometers_collide() -> None:
    """Why the driver never uses bypass: with every channel open, 0x0C is five chips at once."""
    sources = [SyntheticSource(mag_ut=(10.0 * (i + 1), 3.0 * i, -40.0)) for i in range(5)]
    bus, mux, chips = make_icm_rig(5, sources=sources)
    for ch in range(5):
        bus.write_byte(0x70, 1 << ch)
        bus.write_byte_data(0x68, 0x06, 0x01)  # PWR_MGMT_1: wake
        bus.write_byte_data(0x68, 0x0F, 0x02)  # INT_PIN_CFG: BYPASS_EN
        bus.write_byte_data(0x0C, 0x31, 0x01)  # CNTL2: single measurement
        alone = bus.read_i2c_block_data(0x0C, 0x11, 2)
        assert int.from_bytes(bytes(alone), "little", signed=True) == round(10.0 * (ch + 1) / 0.15)
    bus.write_byte(0x70, 0x1F)  # all five channels
    assert bus.read_byte_data(0x0C, 0x01) == 0x09  # identical IDs hide the problem ...
    for chip in chips:
        assert chip.ak is not None
        chip.ak.write_reg(0x31, 0x01)
    both = bus.read_i2c_block_data(0x0C, 0x11, 2)
    value = int.from_bytes(bytes(both), "little", signed=True)
    singles = {round(10.0 * (i + 1) / 0.15) for i in range(5)}
    assert value not in singles  # ... but the data are the wired-AND of five chips: garbage
