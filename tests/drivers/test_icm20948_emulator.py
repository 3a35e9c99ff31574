"""The ICM-20948 emulator's own behaviour, register by register (what the drivers rely on)."""

from __future__ import annotations

from drivers.imu import icm20948 as icm
from drivers.sim.fake_i2c import FakeIcm20948, FakeSMBus, ManualClock, SyntheticSource

M = icm.ICM20948_MAP
A = 0x68


def _awake(clk: ManualClock, **kw: object) -> tuple[FakeSMBus, FakeIcm20948]:
    chip = FakeIcm20948(SyntheticSource(), clk.now_ns, **kw)  # type: ignore[arg-type]
    bus = FakeSMBus({A: chip})
    bus.write_byte_data(A, M["PWR_MGMT_1"].addr, M["PWR_MGMT_1"].pack(CLKSEL=1))
    return bus, chip


def test_reset_values_banks_and_auto_increment() -> None:
    clk = ManualClock()
    bus, chip = _awake(clk)
    assert bus.read_byte_data(A, 0x00) == 0xEA
    bus.write_byte_data(A, 0x7F, M["REG_BANK_SEL"].pack(USER_BANK=2))
    assert bus.read_byte_data(A, 0x7F) == 0x20
    assert bus.read_byte_data(A, M["GYRO_CONFIG_1"].addr) == M["GYRO_CONFIG_1"].reset
    bus.write_i2c_block_data(A, M["ACCEL_SMPLRT_DIV_1"].addr, [0x01, 0x23])  # auto-increment
    assert chip.banks[2][0x10:0x12] == bytes([0x01, 0x23])
    bus.write_byte_data(A, 0x7F, 0)
    bus.write_byte_data(A, M["PWR_MGMT_1"].addr, M["PWR_MGMT_1"].pack(DEVICE_RESET=1))
    assert chip.bank == 0 and chip.banks[2][0x10:0x12] == bytes(2)
    assert bus.read_byte_data(A, M["PWR_MGMT_1"].addr) == 0x41  # asleep, CLKSEL 1


def test_asleep_chip_makes_no_samples_and_awake_one_runs_at_its_divider() -> None:
    clk = ManualClock()
    chip = FakeIcm20948(SyntheticSource(), clk.now_ns)
    bus = FakeSMBus({A: chip})
    clk.sleep(1.0)
    bus.read_byte_data(A, 0)
    assert chip.samples == 0
    bus.write_byte_data(A, M["PWR_MGMT_1"].addr, 0x01)
    clk.sleep(1.0)
    bus.read_byte_data(A, 0)
    assert chip.samples == 1125  # divider 0 after reset
    bus.write_byte_data(A, 0x7F, 0x20)
    bus.write_byte_data(A, M["GYRO_SMPLRT_DIV"].addr, 4)
    clk.sleep(1.0)
    bus.read_byte_data(A, 0)
    assert chip.samples == 1125 + 225


def _fifo_on(bus: FakeSMBus, mode: int) -> None:
    bus.write_byte_data(A, 0x7F, 0x20)
    bus.write_byte_data(A, M["GYRO_SMPLRT_DIV"].addr, 4)
    bus.write_byte_data(A, 0x7F, 0x00)
    bus.write_byte_data(A, M["FIFO_EN_2"].addr, M["FIFO_EN_2"].pack(ACCEL_FIFO_EN=1))
    bus.write_byte_data(A, M["FIFO_MODE"].addr, mode)
    bus.write_byte_data(A, M["USER_CTRL"].addr, M["USER_CTRL"].pack(FIFO_EN=1))


def test_fifo_count_latch_burst_reads_and_modes() -> None:
    clk = ManualClock()
    bus, chip = _awake(clk)
    _fifo_on(bus, mode=0x1F)  # snapshot
    clk.sleep(10 / 225 + 1e-6)
    hi, lo = bus.read_i2c_block_data(A, M["FIFO_COUNTH"].addr, 2)
    assert (hi << 8 | lo) == 60  # ten 6-byte accel records
    data = bus.read_i2c_block_data(A, M["FIFO_R_W"].addr, 12)  # FIFO_R_W does not increment
    assert len(set(bytes(data[0:6]) + bytes(data[6:12]))) <= 3 and data[0:6] == data[6:12]
    clk.sleep(1.0)  # 225 records would need 1350 bytes: full at 85 records (510 bytes)
    assert bus.read_byte_data(A, M["INT_STATUS_2"].addr) == 0x1F
    assert bus.read_byte_data(A, M["INT_STATUS_2"].addr) == 0  # clear on read
    hi, lo = bus.read_i2c_block_data(A, M["FIFO_COUNTH"].addr, 2)
    assert (hi << 8 | lo) == 510 and len(chip.fifo) % 6 == 0  # snapshot keeps alignment
    bus.write_byte_data(A, M["FIFO_RST"].addr, 0x1F)
    bus.write_byte_data(A, M["FIFO_RST"].addr, 0x00)
    assert len(chip.fifo) == 0
    bus.write_byte_data(A, M["FIFO_MODE"].addr, 0)  # stream: the oldest bytes are overwritten
    clk.sleep(1.0)
    bus.read_byte_data(A, 0)
    assert len(chip.fifo) == 512  # 512 is not a multiple of 6: records are now misaligned


def test_slave4_nack_and_done() -> None:
    clk = ManualClock()
    bus, chip = _awake(clk, has_mag=False)
    bus.write_byte_data(A, M["USER_CTRL"].addr, M["USER_CTRL"].pack(I2C_MST_EN=1))
    bus.write_byte_data(A, 0x7F, 0x30)
    bus.write_byte_data(A, M["I2C_SLV4_ADDR"].addr, 0x80 | 0x0C)
    bus.write_byte_data(A, M["I2C_SLV4_REG"].addr, 0x01)
    bus.write_byte_data(A, M["I2C_SLV4_CTRL"].addr, 0x80)
    bus.write_byte_data(A, 0x7F, 0x00)
    status = M["I2C_MST_STATUS"].unpack(bus.read_byte_data(A, M["I2C_MST_STATUS"].addr))
    assert status["I2C_SLV4_DONE"] == 1 and status["I2C_SLV4_NACK"] == 1  # no magnetometer
