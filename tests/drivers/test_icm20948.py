"""Our ICM-20948 / imu+i2c driver against the register-level emulator."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import DeviceMismatch, DeviceNotFound, DriverError
from drivers.imu import icm20948 as icm
from drivers.imu.i2c import I2cImuDriver, I2cUri
from drivers.imu.registers import Field, Register, RegisterError, RegisterMap
from drivers.registry import open_imu
from drivers.sim.fake_i2c import (
    BlockSource,
    FakeIcm20948,
    FakeSMBus,
    FakeTca9548a,
    ManualClock,
    SyntheticSource,
    make_icm_rig,
)
from edge.types import EventKind, ImuScales, RawImuBlock, SampleFlags

URI = "imu+i2c://1/0x68?model=icm20948&mux=0x70&channel={ch}#node{ch}"


def _driver(bus: object, clk: ManualClock, ch: int = 3, extra: str = "",
            sysfs: str = "/nonexistent") -> I2cImuDriver:
    return I2cImuDriver(URI.format(ch=ch) .replace("#", extra + "#"), bus_factory=lambda n: bus,
                        clock_ns=clk.now_ns, sleep=clk.sleep, sysfs_root=sysfs)


def _rig(clk: ManualClock, **kw: object):
    sources = [SyntheticSource(yaw_rate_rps=0.1 * (i + 1), mag_ut=(20.0, 5.0 * i, -44.0), seed=i)
               for i in range(5)]
    return make_icm_rig(5, now_ns=clk.now_ns, sources=sources, **kw)  # type: ignore[arg-type]


# --- register machinery --------------------------------------------------------------------------
def test_register_fields_pack_and_refuse_bad_values() -> None:
    r = Register("X", 0x01, 2, (Field("A", 3, 3), Field("B", 0)))
    assert r.pack(A=5, B=1) == 0b101001
    assert r.pack(0xFF, A=0) == 0xC7
    assert r.unpack(0b101001) == {"A": 5, "B": 1}
    with pytest.raises(RegisterError, match="does not fit field A"):
        r.pack(A=8)
    with pytest.raises(RegisterError, match="no field 'C'.*fields: A, B"):
        r.pack(C=1)
    with pytest.raises(RegisterError, match="share bank 0 address 0x01"):
        RegisterMap("t", (Register("P", 1), Register("Q", 1)))
    with pytest.raises(RegisterError, match=r"accepted: 2, 4, 8, 16 g"):
        icm.ACCEL_RANGES.option(3.0)


def test_scales_sit_next_to_codes() -> None:
    assert icm.ACCEL_RANGES.option(8.0).code == 2
    assert icm.ACCEL_RANGES.option(8.0).si_per_lsb == pytest.approx(9.80665 / 4096)
    assert icm.GYRO_RANGES.option(2000.0).si_per_lsb == pytest.approx(np.radians(1 / 16.4))
    assert icm.odr_hz(4) == 225.0 and icm.divider_for(225.0) == 4


# --- URI -----------------------------------------------------------------------------------------
def test_uri_parsing_and_errors() -> None:
    u = I2cUri.parse("imu+i2c://1/0x69?model=icm20948&mux=0x71&channel=4&odr=112.5#torso")
    assert (u.bus, u.addr, u.mux, u.channel, u.node, u.odr_hz) == (1, 0x69, 0x71, 4, "torso", 112.5)
    assert I2cUri.parse("imu+i2c://0/0x68").node == "i2c0-0x68"
    for bad, msg in [
        ("imu+i2c://x/0x68", "bus must be a number"),
        ("imu+i2c://1/zz", "address must be like 0x68"),
        ("imu+i2c://1/0x68?model=bmi160", "known: icm20948, lsm6dso"),
        ("imu+i2c://1/0x68?mux=0x70", "needs channel"),
        ("imu+i2c://1/0x68?mux=0x70&channel=9", "channels are 0..7"),
        ("imu+i2c://1/0x68?mux=0x60&channel=1", "0x70..0x77"),
        ("imu+i2c://1/0x68?speed=3", "unknown option"),
    ]:
        with pytest.raises(DriverError, match=msg):
            I2cUri.parse(bad)
    assert isinstance(open_imu("imu+i2c://1/0x68"), I2cImuDriver)


# --- probing -------------------------------------------------------------------------------------
def test_wrong_chip_error_names_bus_address_value_and_expected() -> None:
    clk = ManualClock()
    mux = FakeTca9548a({3: {0x68: FakeIcm20948(who_am_i=0x71, now_ns=clk.now_ns)}})
    with pytest.raises(DeviceMismatch) as e:
        _driver(FakeSMBus({0x70: mux}), clk).open()
    text = str(e.value)
    for part in ("I2C bus 1", "address 0x68", "channel 3", "read 0x71", "expected 0xea"):
        assert part in text


def test_missing_chip_and_missing_mux_are_told_apart() -> None:
    clk = ManualClock()
    bus, mux, chips = _rig(clk)
    with pytest.raises(DeviceNotFound, match=r"ICM-20948 at I2C bus 1 address 0x68 .*channel 6"):
        _driver(bus, clk, ch=6).open()
    with pytest.raises(DeviceNotFound, match="TCA9548A multiplexer at I2C bus 1 address 0x70"):
        _driver(FakeSMBus({}), clk).open()


def test_init_writes_the_configuration_and_keeps_bypass_off() -> None:
    clk = ManualClock()
    bus, mux, chips = _rig(clk)
    drv = _driver(bus, clk, ch=3)
    drv.open()
    c = chips[3]
    m = icm.ICM20948_MAP
    assert m["GYRO_CONFIG_1"].unpack(c.banks[2][0x01]) == {
        "GYRO_DLPFCFG": 3, "GYRO_FS_SEL": 3, "GYRO_FCHOICE": 1}
    assert m["ACCEL_CONFIG"].unpack(c.banks[2][0x14])["ACCEL_FS_SEL"] == 2
    assert c.banks[2][0x00] == 4 and c.banks[2][0x11] == 4
    assert not c.banks[0][0x0F] & 0x02  # BYPASS_EN
    assert c.ak is not None and c.ak.mode == 8  # continuous 100 Hz
    assert c.banks[3][0x03] == 0x8C and c.banks[3][0x05] == 0x89  # slave 0: read 9 from 0x0C
    with pytest.raises(OSError):
        bus.read_byte_data(0x0C, 0x01)  # nothing on the host bus at 0x0C
    assert drv.scales is not None and drv.scales.odr_hz == 225.0
    assert "225.0 Hz" in drv.info and "user-space" in drv.info
    drv.close()
    drv.close()  # idempotent
    assert c.banks[0][0x06] & 0x40  # asleep again


# --- streaming -----------------------------------------------------------------------------------
def test_five_chips_on_one_bus_give_the_right_values_at_the_right_rate() -> None:
    clk = ManualClock()
    bus, mux, chips = _rig(clk)
    drivers = [_driver(bus, clk, ch=ch) for ch in range(5)]
    for d in drivers:
        d.open()
    for d in drivers:  # drain what piled up while the others were being set up
        d.read(0.05)
    got: dict[int, list] = {ch: [] for ch in range(5)}
    t0 = clk.now_ns()
    while clk.now_ns() - t0 < 1_000_000_000:
        for ch, d in enumerate(drivers):
            got[ch] += d.read(0.005)
    for ch, samples in got.items():
        assert 215 <= len(samples) <= 240, (ch, len(samples))
        t = np.array([s.t_sample_ns for s in samples])
        assert np.all(np.diff(t) > 0)
        assert (t[-1] - t[0]) * 225 / 1e9 == pytest.approx(len(samples) - 1, abs=2)
        dt = np.diff(t) / 1e6
        assert np.median(dt) == pytest.approx(1000 / 225, rel=0.01)
        seq = [s.seq for s in samples]
        assert seq == list(range(seq[0], seq[0] + len(samples)))  # no gaps
        acc = np.array([s.acc_mps2 for s in samples])
        np.testing.assert_allclose(acc, np.tile([0, 0, 9.81], (len(samples), 1)),
                                   atol=9.81 / 4096)
        gyro = np.array([s.gyro_rps for s in samples])
        assert np.allclose(gyro[:, 2], 0.1 * (ch + 1), atol=np.radians(1 / 16.4))
        mag = np.array([s.mag_ut for s in samples])
        fresh = np.array([not s.flags & SampleFlags.MAG_STALE for s in samples])
        assert 0.35 < fresh.mean() < 0.55  # 100 Hz magnetometer in a 225 Hz stream
        assert np.allclose(np.hypot(mag[:, 0], mag[:, 1]), np.hypot(20.0, 5.0 * ch), atol=0.3)
        assert np.allclose(mag[:, 2], -44.0, atol=0.15)
        assert samples[0].acc_raw == (0, 0, round(9.81 / 9.80665 * 4096))  # 1 LSB = g0/4096
        assert samples[0].temp_c == pytest.approx(30.0, abs=0.01)
    assert bus.stats["i2c_rdwr"] > 0  # FIFO reads above 32 bytes used a combined transfer


def test_fifo_overflow_is_reported_and_the_stream_recovers() -> None:
    clk = ManualClock()
    bus, mux, chips = _rig(clk)
    d = _driver(bus, clk, ch=0)
    d.open()
    first = d.read(0.1) + d.read(0.1)
    d.poll_events()
    clk.sleep(0.3)  # 512-byte FIFO holds 22 records = 98 ms
    late = d.read(0.1)
    assert len(late) == 512 // 23
    assert late[-1].flags & SampleFlags.FIFO_OVERFLOW
    after = d.read(0.1) + d.read(0.1)
    events = d.poll_events()
    kinds = [e.kind for e in events]
    assert kinds.count(EventKind.DROPS) == 2
    lost = [e.data["lost"] for e in events if "lost" in e.data][0]
    assert lost == pytest.approx(0.3 * 225 - 22, abs=3)
    t = [s.t_sample_ns for s in first + late + after]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))
    assert after[0].seq > late[-1].seq + 1


def test_samples_from_raw_blocks_of_the_simulated_rig() -> None:
    clk = ManualClock()
    scales = ImuScales("sim", 16.0, 2000.0, 9.80665 / 2048, np.radians(1 / 16.4), 0.15, 225.0)
    n = 450
    t = clk.now_ns() + (np.arange(n) * 1e9 / 225).astype(np.int64)
    ramp = np.linspace(-1000, 1000, n).astype(np.int16)
    acc = np.stack([ramp, -ramp, np.full(n, 2048, np.int16)], axis=1)
    gyro = np.stack([ramp, ramp, ramp], axis=1).astype(np.int16)
    mag = np.tile(np.array([100, -50, -300], np.int16), (n, 1))
    block = RawImuBlock(t, acc, gyro, mag, np.full(n, 25.0), np.zeros(n, np.uint8))
    chip = FakeIcm20948(BlockSource([block], scales), clk.now_ns)
    d = _driver(FakeSMBus({0x70: FakeTca9548a({3: {0x68: chip}})}), clk, ch=3)
    d.open()
    out = []
    while len(out) < 200:
        out += d.read(0.05)
    acc_si = np.array([s.acc_mps2 for s in out])
    assert np.allclose(acc_si[:, 2], 9.80665, atol=1e-9)  # 2048 block counts of g0/2048
    # +-8 g on the chip: each block count (1/2048 g) is two chip counts
    assert np.all(np.abs(np.array([s.acc_raw[0] for s in out]) % 2) == 0)
    assert np.allclose(np.array([s.mag_ut for s in out])[-1], [15.0, -7.5, -45.0], atol=0.16)
    assert np.all(np.diff(acc_si[:, 0]) >= -1e-9)  # the ramp arrives in order


def test_kernel_mux_mode_uses_the_channel_adapter(tmp_path: Path) -> None:
    clk = ManualClock()
    bus, mux, chips = _rig(clk)
    dev = tmp_path / "bus" / "i2c" / "devices" / "1-0070"
    dev.mkdir(parents=True)
    adapters = tmp_path / "devices" / "platform" / "i2c-1"
    for ch in range(8):
        (adapters / f"i2c-{10 + ch}").mkdir(parents=True)
        os.symlink(adapters / f"i2c-{10 + ch}", dev / f"channel-{ch}")
    opened: list[int] = []

    def factory(n: int) -> FakeSMBus:
        opened.append(n)
        return mux.channel_bus(n - 10)

    d = I2cImuDriver(URI.format(ch=2), bus_factory=factory, clock_ns=clk.now_ns,
                     sleep=clk.sleep, sysfs_root=str(tmp_path))
    d.open()
    assert opened == [12] and "kernel (/dev/i2c-12)" in d.info
    assert len(d.read(0.1) + d.read(0.1)) > 5
    assert mux.writes == 0  # the kernel selects the channel, we never touched 0x70
    with pytest.raises(DeviceNotFound, match="dtoverlay=i2c-mux,pca9548"):
        I2cImuDriver(URI.format(ch=2).replace("#", "&muxmode=kernel#"), bus_factory=factory,
                     sysfs_root="/nonexistent").open()


def test_unplugged_chip_reconnects_with_backoff() -> None:
    clk = ManualClock()
    bus, mux, chips = _rig(clk)
    d = _driver(bus, clk, ch=1)
    d.open()
    assert d.read(0.1) or d.read(0.1)
    del mux.channels[1][0x68]  # the node's cable is pulled
    assert d.read(0.1) == []
    assert any(e.kind is EventKind.DISCONNECTED for e in d.poll_events())
    for _ in range(10):
        assert d.read(0.2) == []
    assert any(e.kind is EventKind.ERROR and "next try" in e.message for e in d.poll_events())
    mux.channels[1][0x68] = chips[1]  # plugged back in
    got = []
    for _ in range(60):
        got += d.read(0.2)
    assert got and any(e.kind is EventKind.CONNECTED for e in d.poll_events())


@pytest.mark.parametrize("ppm", [0.0, 4000.0])
def test_fifo_stamps_fit_the_chip_clock_better_than_read_times(ppm: float) -> None:
    """Stamps against the emulator's true record times, with 0..3 ms of host scheduling jitter
    (and 60 ms stalls 2 % of the time) and a chip clock off by ``ppm``: stamp=read is late by
    about P/2 plus the wake-up delay and spread over a period; stamp=fit learns the rate and
    the phase from the drains' bounds."""
    errors: dict[str, np.ndarray] = {}
    for stamp in ("read", "fit"):
        clk = ManualClock()
        rng = np.random.default_rng(7)
        chip = FakeIcm20948(SyntheticSource(), clk.now_ns, clock_ppm=ppm)
        bus = FakeSMBus({0x70: FakeTca9548a({0: {0x68: chip}})})

        def late_sleep(s: float, clk: ManualClock = clk,
                       rng: np.random.Generator = rng) -> None:
            # the OS wakes the reader up late, and 2 % of the time very late (a busy board)
            stall = 0.06 if rng.uniform() < 0.02 else 0.0
            clk.sleep(s + float(rng.uniform(0, 0.003)) + stall)

        d = I2cImuDriver(URI.format(ch=0).replace("#", f"&stamp={stamp}#"),
                         bus_factory=lambda n, bus=bus: bus, clock_ns=clk.now_ns,
                         sleep=late_sleep, sysfs_root="/nonexistent")
        d.open()
        out = []
        while clk.now_ns() < 12e9:
            out += d.read(0.05)
        true = np.array(chip.pushed_times[: len(out)], dtype=np.int64)
        got = np.array([s.t_sample_ns for s in out], dtype=np.int64)
        keep = true > 6e9  # after the fit has seen a few seconds
        errors[stamp] = (got - true)[keep] / 1e6  # ms
    read, fit = errors["read"], errors["fit"]
    rms_read = float(np.sqrt(np.mean(read**2)))
    rms_fit = float(np.sqrt(np.mean(fit**2)))
    print(f"ppm={ppm:g}: stamp error RMS read {rms_read:.3f} ms (mean {read.mean():.3f}), "
          f"fit {rms_fit:.3f} ms (mean {fit.mean():.3f}, max {np.abs(fit).max():.3f})")
    # a read time is never before the newest sample; older ones are off by the rate error only
    # (up to 22 records x 4000 ppm x 4.4 ms = 0.39 ms)
    assert np.all(read >= -0.4)
    assert rms_fit < 0.25 and np.max(np.abs(fit)) < 1.0
    assert rms_fit < rms_read / 3


def test_five_fake_chips_replay_the_simulated_rig_exactly() -> None:
    """The simulated rig's raw blocks (same ranges as the driver's defaults) go through the
    emulated chips, the mux and the driver and come out as the same counts, in order."""
    rig_mod = pytest.importorskip("drivers.sim.rig")
    scen = Path(__file__).resolve().parents[2] / "drivers" / "sim" / "scenarios" / "short_test.toml"
    if not scen.exists():
        pytest.skip(f"no {scen}")
    rig = rig_mod.Rig.from_scenario(scen, seed=3)
    blocks = rig.imu_blocks()
    scales = rig.imu_scales
    assert (scales.acc_fs_g, scales.gyro_fs_dps) == (8.0, 2000.0)
    clk = ManualClock(start_ns=10_000_000_000)
    segs = list(blocks)
    sources = [BlockSource([blocks[seg]], scales) for seg in segs]
    # each chip's clock runs at its node's rate (the rig's node clocks are off by tens of ppm)
    ppm = [(1e9 / 225 / float(np.diff(blocks[seg].t_true_ns).mean()) - 1) * 1e6 for seg in segs]
    bus, mux, chips = make_icm_rig(5, now_ns=clk.now_ns, sources=sources, clock_ppm=ppm)
    drivers = [_driver(bus, clk, ch=ch) for ch in range(5)]
    for d in drivers:
        d.open()
    for chip, src in zip(chips, sources, strict=True):
        # and samples half-way between two rig samples, so the hold never picks a neighbour
        t_next = chip._anchor_ns + chip._k * chip.period_ns
        src.t_ns = src.t_ns - src.t_ns[0] + int(t_next - chip.period_ns / 2)
    for d in drivers:
        d.read(0.05)
    got: dict[int, list] = {ch: [] for ch in range(5)}
    while clk.now_ns() < 10_000_000_000 + 3.0e9:
        for ch, d in enumerate(drivers):
            got[ch] += d.read(0.01)
    for ch, seg in enumerate(segs):
        acc = np.array([s.acc_raw for s in got[ch]])
        gyro = np.array([s.gyro_raw for s in got[ch]])
        ref_a = blocks[seg].acc.astype(np.int64)
        ref_g = blocks[seg].gyro.astype(np.int64)
        # find where the driver's stream starts in the block and compare the run
        start = int(np.flatnonzero(np.all(ref_a == acc[0], axis=1))[0])
        n = min(len(acc), len(ref_a) - start)
        assert n > 400
        np.testing.assert_array_equal(acc[:n], ref_a[start:start + n])
        np.testing.assert_array_equal(gyro[:n], ref_g[start:start + n])


def test_five_chips_fit_on_one_400_khz_bus() -> None:
    """Bus load of the product wiring (five chips, 225 Hz, mag + temperature in the FIFO,
    user-space mux selection, 20 ms drains), counted in SCL clocks on the fake bus."""
    clk = ManualClock()
    bus, mux, chips = _rig(clk)
    drivers = [_driver(bus, clk, ch=ch) for ch in range(5)]
    for d in drivers:
        d.open()
    for d in drivers:
        d.read(0.05)
    c0, t0 = bus.scl_clocks, clk.now_ns()
    n = 0
    while clk.now_ns() - t0 < 2e9:
        for d in drivers:
            n += len(d.read(0.005))
    load = (bus.scl_clocks - c0) / ((clk.now_ns() - t0) / 1e9) / 400e3
    print(f"bus load at 400 kHz: {100 * load:.1f} % for {n / 2 / 5:.0f} samples/s per chip")
    assert load < 0.8  # leaves room for retries and clock stretching
