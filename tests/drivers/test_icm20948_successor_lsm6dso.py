"""The ICM-20948's successor family: LSM6DSO + LIS3MDL, driver against the emulator."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.errors import DeviceMismatch
from drivers.imu import lsm6dso as st
from drivers.imu.i2c import I2cImuDriver
from drivers.sim.fake_i2c import (
    FakeLis3mdl,
    FakeLsm6dso,
    FakeSMBus,
    FakeTca9548a,
    ManualClock,
    SyntheticSource,
    make_st_rig,
)
from edge.types import EventKind, SampleFlags

URI = "imu+i2c://1/0x6a?model=lsm6dso&mux=0x70&channel={ch}#st{ch}"


def _driver(bus: object, clk: ManualClock, ch: int) -> I2cImuDriver:
    return I2cImuDriver(URI.format(ch=ch), bus_factory=lambda n: bus, clock_ns=clk.now_ns,
                        sleep=clk.sleep, sysfs_root="/nonexistent")


def test_tagged_words_pair_by_counter_and_skip_other_sensors() -> None:
    def word(tag: int, cnt: int, xyz: tuple[int, int, int]) -> bytes:
        return bytes([(tag << 3) | (cnt << 1)]) + b"".join(
            v.to_bytes(2, "little", signed=True) for v in xyz)

    data = (word(st.TAG_ACCEL, 1, (1, 2, 3))  # its gyro word was lost to an overflow
            + word(st.TAG_GYRO, 2, (10, 11, 12)) + word(st.TAG_TEMP, 2, (0, 0, 0))
            + word(st.TAG_ACCEL, 2, (4, 5, 6))
            + word(st.TAG_ACCEL, 3, (7, 8, 9)) + word(st.TAG_GYRO, 3, (-1, -2, -3))
            + b"\x00\x01")  # a partial word is ignored
    acc, gyro, unknown = st.parse_tagged_fifo(data)
    assert acc.tolist() == [[4, 5, 6], [7, 8, 9]]
    assert gyro.tolist() == [[10, 11, 12], [-1, -2, -3]]
    assert unknown == 0


def test_streams_at_208_hz_with_the_magnetometer_at_80_hz() -> None:
    clk = ManualClock()
    srcs = [SyntheticSource(yaw_rate_rps=0.2 * (i + 1), mag_ut=(25.0, 0.0, -40.0))
            for i in range(5)]
    bus, mux, nodes = make_st_rig(5, now_ns=clk.now_ns, sources=srcs)
    drivers = [_driver(bus, clk, ch) for ch in (0, 4)]
    for d in drivers:
        d.open()
        d.read(0.05)
    got: dict[int, list] = {0: [], 1: []}
    t0 = clk.now_ns()
    while clk.now_ns() - t0 < 1_000_000_000:
        for i, d in enumerate(drivers):
            got[i] += d.read(0.005)
    for i, ch in enumerate((0, 4)):
        s = got[i]
        assert 200 <= len(s) <= 225
        t = np.array([x.t_sample_ns for x in s])
        assert np.all(np.diff(t) > 0)
        assert np.median(np.diff(t)) == pytest.approx(1e9 / 208, rel=0.01)
        acc = np.array([x.acc_mps2 for x in s])
        assert np.allclose(acc[:, 2], 9.81, atol=0.0025) and np.allclose(acc[:, :2], 0)
        gyro = np.array([x.gyro_rps for x in s])
        assert np.allclose(gyro[:, 2], 0.2 * (ch + 1), atol=np.radians(0.07))
        mag = np.array([x.mag_ut for x in s])
        assert np.allclose(np.hypot(mag[:, 0], mag[:, 1]), 25.0, atol=0.05)
        fresh = sum(not x.flags & SampleFlags.MAG_STALE for x in s)
        assert 35 <= fresh <= 52  # one fresh value per drain (50 drains/s, 80 Hz magnetometer)
        assert s[0].temp_c == pytest.approx(30.0, abs=0.01)
    assert drivers[0].scales is not None
    assert drivers[0].scales.mag_ut_per_lsb == pytest.approx(100 / 6842)


def test_continuous_fifo_overflow_keeps_the_newest_and_counts_the_loss() -> None:
    clk = ManualClock()
    bus, mux, nodes = make_st_rig(1, now_ns=clk.now_ns)
    d = _driver(bus, clk, 0)
    d.open()
    before = d.read(0.1) + d.read(0.1)
    d.poll_events()
    clk.sleep(4.0)  # 512 words = 256 samples = 1.23 s at 208 Hz
    late = d.read(0.1)
    assert len(late) in (255, 256) and late[0].flags & SampleFlags.FIFO_OVERFLOW
    after = d.read(0.1)
    ev = [e for e in d.poll_events() if e.kind is EventKind.DROPS]
    lost = [e.data["lost"] for e in ev if "lost" in e.data]
    assert lost and lost[0] == pytest.approx(4.0 * 208 - 256, abs=5)
    t = [x.t_sample_ns for x in before + late + after]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))
    assert after and after[0].seq == late[-1].seq + 1


def test_wrong_magnetometer_is_named_with_its_address() -> None:
    clk = ManualClock()
    mag = FakeLis3mdl(now_ns=clk.now_ns)
    mag.regs[0x0F] = 0x40  # planted: not a LIS3MDL
    bus = FakeSMBus({0x70: FakeTca9548a({1: {0x6A: FakeLsm6dso(now_ns=clk.now_ns), 0x1C: mag}})})
    with pytest.raises(DeviceMismatch, match=r"LIS3MDL at I2C bus 1 address 0x1c .*read 0x40, "
                                             r"expected 0x3d"):
        _driver(bus, clk, 1).open()


def test_lis3mdl_increments_only_with_the_subaddress_flag() -> None:
    clk = ManualClock()
    m = FakeLis3mdl(SyntheticSource(mag_ut=(30.0, -20.0, 10.0)), clk.now_ns)
    bus = FakeSMBus({0x1C: m})
    bus.write_byte_data(0x1C, 0x22, 0x00)  # continuous
    clk.sleep(0.1)
    same = bus.read_i2c_block_data(0x1C, 0x28, 4)
    assert same[0] == same[1] == same[2] == same[3]
    inc = bytes(bus.read_i2c_block_data(0x1C, 0x28 | 0x80, 6))
    xyz = np.frombuffer(inc, "<i2").astype(np.float64) * 100 / 6842
    np.testing.assert_allclose(xyz, [30.0, -20.0, 10.0], atol=0.02)


def test_record_times_fit_the_chip_clock() -> None:
    """The FIFO clock fit works for the LSM6DSO too (208 Hz, a chip clock 2000 ppm slow, late
    wake-ups): stamps against the emulator's true sample times."""
    clk = ManualClock()
    rng = np.random.default_rng(3)
    imu = FakeLsm6dso(SyntheticSource(), clk.now_ns, clock_ppm=-2000.0)
    bus = FakeSMBus({0x70: FakeTca9548a({0: {0x6A: imu, 0x1C: FakeLis3mdl(now_ns=clk.now_ns)}})})

    def late_sleep(s: float) -> None:
        clk.sleep(s + float(rng.uniform(0, 0.003)))

    d = I2cImuDriver(URI.format(ch=0), bus_factory=lambda n: bus, clock_ns=clk.now_ns,
                     sleep=late_sleep, sysfs_root="/nonexistent")
    d.open()
    out = []
    while clk.now_ns() < 10e9:
        out += d.read(0.05)
    true = np.array(imu.pushed_times[: len(out)], dtype=np.int64)
    got = np.array([s.t_sample_ns for s in out], dtype=np.int64)
    err = ((got - true) / 1e6)[true > 5e9]
    assert float(np.sqrt(np.mean(err**2))) < 0.25 and np.abs(err).max() < 1.0
