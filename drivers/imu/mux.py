"""TI TCA9548A 1-to-8 I2C switch: five identical IMUs at one address, one per channel.

Two ways to reach a chip behind the switch; both are supported and chosen per URI with
``muxmode=auto|kernel|user`` (``imu+i2c://1/0x68?model=icm20948&mux=0x70&channel=3``):

Kernel i2c-mux (preferred on a product board)
    Let Linux own the switch; it then creates one adapter, ``/dev/i2c-N``, per channel and selects
    the channel itself around every transfer, with the bus locked, so any number of processes can
    use the chips safely. On a Raspberry Pi add ``dtoverlay=i2c-mux,pca9548,addr=0x70`` to
    config.txt (the TCA9548A is register compatible with the PCA9548), or at run time
    ``echo pca9548 0x70 | sudo tee /sys/bus/i2c/devices/i2c-1/new_device``. The kernel links
    each channel's adapter from the switch's device: ``/sys/bus/i2c/devices/1-0070/channel-3 ->
    i2c-N``; :func:`kernel_channel_bus` follows that link. Once the kernel driver is bound,
    writes to 0x70 from user space fail with EBUSY, which is why ``auto`` looks there first.

User-space selection (no overlay needed)
    The host writes the control byte (bit n = channel n) to the switch at 0x70 before talking
    to a chip. :class:`UserSpaceMux` does that at the start of every transaction, under a lock
    shared by every driver on the same bus in this process (:func:`bus_lock`), so the five
    readers of one bus cannot interleave a channel switch into another's FIFO read. It does not
    protect against a second process on the same bus: run one kinefuse service per bus.
    The selection is rewritten every time (one byte, ~50 us at 400 kHz) rather than cached, so a
    switch that was reset by a brown-out or touched by another tool is put right at once.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

from drivers.errors import DeviceNotFound, DriverError

TCA9548A_ADDRESSES = tuple(range(0x70, 0x78))  # A2..A0 pins
CHANNELS = 8

_LOCKS: dict[str, threading.RLock] = {}
_LOCKS_GUARD = threading.Lock()


def bus_lock(bus_id: str) -> threading.RLock:
    """The process-wide lock for one bus (keyed by its name, e.g. "1" or "/dev/i2c-1")."""
    with _LOCKS_GUARD:
        lock = _LOCKS.get(bus_id)
        if lock is None:
            lock = _LOCKS[bus_id] = threading.RLock()
        return lock


def check_channel(channel: int) -> int:
    if not 0 <= channel < CHANNELS:
        raise DriverError(f"TCA9548A channel {channel} does not exist (channels are 0..7)")
    return channel


def check_mux_address(addr: int) -> int:
    if addr not in TCA9548A_ADDRESSES:
        raise DriverError(
            f"TCA9548A address {addr:#04x} is impossible (0x70..0x77, set by pins A2..A0)"
        )
    return addr


def kernel_channel_bus(parent_bus: int, mux_addr: int, channel: int,
                       sysfs_root: str | os.PathLike[str] = "/sys") -> int | None:
    """The /dev/i2c-N number the kernel's i2c-mux made for ``channel``, or None when no kernel
    mux driver is bound at ``mux_addr`` on ``parent_bus``."""
    check_channel(channel)
    dev = Path(sysfs_root) / "bus" / "i2c" / "devices" / f"{parent_bus}-{mux_addr:04x}"
    link = dev / f"channel-{channel}"
    if not link.exists():
        return None
    name = Path(os.path.realpath(link)).name  # ".../i2c-7"
    if not name.startswith("i2c-") or not name[4:].isdigit():
        raise DriverError(f"{link} points to {name!r}, not an i2c-N adapter")
    return int(name[4:])


class UserSpaceMux:
    """Channel selection by writing the TCA9548A control register from user space."""

    def __init__(self, bus: Any, addr: int = 0x70, *, where: str = "") -> None:
        self.bus = bus
        self.addr = check_mux_address(addr)
        self.where = where or f"address {addr:#04x}"

    def select(self, channel: int) -> None:
        """Connect only ``channel``; raises DeviceNotFound naming the switch when it is silent."""
        check_channel(channel)
        try:
            self.bus.write_byte(self.addr, 1 << channel)
        except OSError as exc:
            hint = (" (EBUSY: the kernel's i2c-mux driver owns the switch; use muxmode=kernel "
                    "or remove the overlay)" if getattr(exc, "errno", None) == 16 else
                    "; check the switch's power, its A0..A2 address pins and the wiring")
            raise DeviceNotFound(
                f"TCA9548A multiplexer at {self.where}: selecting channel {channel} failed: "
                f"{exc}{hint}"
            ) from exc

    def read_control(self) -> int:
        value: int = self.bus.read_byte(self.addr)
        return value

    def deselect(self) -> None:
        self.bus.write_byte(self.addr, 0)
