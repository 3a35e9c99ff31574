"""Register maps as data (DESIGN.md "Register maps are data").

A chip's registers and bit fields are declared once, with their names, user banks, masks and reset
values, and each full-scale range table carries its LSB-to-SI scale right next to the register
code that selects it. Driver logic then says ``dev.write("PWR_MGMT_1", CLKSEL=1)`` or
``dev.modify("GYRO_CONFIG_1", GYRO_FS_SEL=3)``; it never writes a bare hex value.

The same declarations drive the register-level emulators in :mod:`drivers.sim.fake_i2c`, so a
typo in an address shows up as a disagreement between the driver and a third-party library run
against the emulator, not silently on both sides.

The I/O seam is :class:`RegisterPort` (one device at one address on an already-opened bus); the
port is injected, chip drivers never open a bus.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Protocol

from drivers.errors import DriverError


class RegisterError(DriverError):
    """A register or field name that does not exist, or a value that does not fit its field."""


@dataclass(frozen=True, slots=True)
class Field:
    """A bit field ``[shift + width - 1 : shift]`` of one register."""

    name: str
    shift: int
    width: int = 1

    @property
    def mask(self) -> int:
        return ((1 << self.width) - 1) << self.shift

    def encode(self, value: int) -> int:
        """The field's bits for ``value``; raises RegisterError when it does not fit."""
        if not 0 <= value < (1 << self.width):
            raise RegisterError(
                f"value {value} does not fit field {self.name} ({self.width} bit(s))"
            )
        return value << self.shift

    def decode(self, byte: int) -> int:
        return (byte & self.mask) >> self.shift


@dataclass(frozen=True, slots=True)
class Register:
    """One 8-bit register: name, address, user bank, bit fields, reset value, access."""

    name: str
    addr: int
    bank: int = 0
    fields: tuple[Field, ...] = ()
    reset: int = 0x00
    access: str = "rw"  # "rw", "r" (read only), "w" (write only), "rc" (clear on read)

    def field(self, name: str) -> Field:
        for f in self.fields:
            if f.name == name:
                return f
        known = ", ".join(f.name for f in self.fields) or "none"
        raise RegisterError(f"register {self.name} has no field {name!r} (fields: {known})")

    def pack(self, base: int = 0, **values: int) -> int:
        """``base`` with the named fields replaced by ``values``."""
        out = base
        for name, value in values.items():
            f = self.field(name)
            out = (out & ~f.mask) | f.encode(int(value))
        return out & 0xFF

    def unpack(self, byte: int) -> dict[str, int]:
        return {f.name: f.decode(byte) for f in self.fields}


@dataclass(frozen=True, slots=True)
class RangeOption:
    """One full-scale setting: ``full_scale`` in the table's display unit, the field code that
    selects it, the datasheet sensitivity (LSB per display unit) and the SI value of one LSB."""

    full_scale: float
    code: int
    lsb_per_unit: float
    si_per_lsb: float


@dataclass(frozen=True, slots=True)
class RangeTable:
    """Full-scale options of one sensor; ``unit`` names the display unit (g, dps, gauss)."""

    name: str
    unit: str
    si_unit: str
    options: tuple[RangeOption, ...]

    def option(self, full_scale: float) -> RangeOption:
        """The option for ``full_scale``; raises RegisterError listing the accepted values."""
        for o in self.options:
            if abs(o.full_scale - full_scale) < 1e-9:
                return o
        accepted = ", ".join(f"{o.full_scale:g}" for o in self.options)
        raise RegisterError(
            f"{self.name}: full scale {full_scale:g} {self.unit} is not supported "
            f"(accepted: {accepted} {self.unit})"
        )

    def by_code(self, code: int) -> RangeOption:
        for o in self.options:
            if o.code == code:
                return o
        raise RegisterError(f"{self.name}: no range has code {code}")


@dataclass(frozen=True)
class RegisterMap:
    """All registers of one chip, looked up by name or by (bank, address)."""

    chip: str
    registers: tuple[Register, ...]
    #: Name of the bank-select register, if the chip has user banks.
    bank_select: str | None = None
    bank_field: str = "USER_BANK"
    _by_name: Mapping[str, Register] = field(init=False, repr=False, compare=False)
    _by_addr: Mapping[tuple[int, int], Register] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        by_name: dict[str, Register] = {}
        by_addr: dict[tuple[int, int], Register] = {}
        for r in self.registers:
            if r.name in by_name:
                raise RegisterError(f"{self.chip}: register {r.name} declared twice")
            if (r.bank, r.addr) in by_addr:
                other = by_addr[(r.bank, r.addr)].name
                raise RegisterError(
                    f"{self.chip}: {r.name} and {other} share bank {r.bank} address {r.addr:#04x}"
                )
            by_name[r.name] = r
            by_addr[(r.bank, r.addr)] = r
        object.__setattr__(self, "_by_name", by_name)
        object.__setattr__(self, "_by_addr", by_addr)

    def __getitem__(self, name: str) -> Register:
        try:
            return self._by_name[name]
        except KeyError:
            raise RegisterError(f"{self.chip} has no register {name!r}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def at(self, bank: int, addr: int) -> Register | None:
        """The register at ``addr`` in ``bank`` (or the bank-independent bank-select register)."""
        reg = self._by_addr.get((bank, addr))
        if reg is None and self.bank_select is not None:
            sel = self._by_name[self.bank_select]
            if sel.addr == addr:
                return sel
        return reg


class RegisterPort(Protocol):
    """One I2C device at one address on an already-opened bus (injected into chip drivers).

    ``read_block`` may be longer than the SMBus 32-byte limit; implementations switch to a
    combined write-then-read transfer (``i2c_rdwr``) for those. ``transaction()`` holds the bus
    (and, behind a multiplexer, the channel) for a group of operations. All methods raise OSError
    from the bus as it comes (callers translate it, naming bus and address).
    """

    where: str

    def read_byte(self, reg: int) -> int: ...

    def write_byte(self, reg: int, value: int) -> None: ...

    def read_block(self, reg: int, length: int) -> bytes: ...

    def transaction(self) -> contextlib.AbstractContextManager[None]: ...


class RegisterDevice:
    """Name-based, bank-aware access to one chip through a :class:`RegisterPort`.

    The current user bank is cached (the chip keeps it until reset); ``forget_bank()`` after a
    device reset. Raises :class:`RegisterError` for unknown names or values that do not fit.
    """

    def __init__(self, port: RegisterPort, regmap: RegisterMap) -> None:
        self.port = port
        self.map = regmap
        self._bank: int | None = None

    def forget_bank(self) -> None:
        self._bank = None

    def select_bank(self, bank: int) -> None:
        if self.map.bank_select is None:
            if bank != 0:
                raise RegisterError(f"{self.map.chip} has no user banks (asked for {bank})")
            return
        if self._bank == bank:
            return
        sel = self.map[self.map.bank_select]
        self.port.write_byte(sel.addr, sel.pack(**{self.map.bank_field: bank}))
        self._bank = bank

    def _reg(self, name: str) -> Register:
        reg = self.map[name]
        if self.map.bank_select is not None and name != self.map.bank_select:
            self.select_bank(reg.bank)
        return reg

    def read(self, name: str) -> int:
        reg = self._reg(name)
        return self.port.read_byte(reg.addr) & 0xFF

    def read_field(self, name: str, field_name: str) -> int:
        return self.map[name].field(field_name).decode(self.read(name))

    def write(self, name: str, **fields: int) -> int:
        """Write the register with the named fields set and all other bits zero; returns it."""
        reg = self._reg(name)
        value = reg.pack(0, **fields)
        self.port.write_byte(reg.addr, value)
        return value

    def write_raw(self, name: str, value: int) -> None:
        """Write a whole-byte register (a threshold, a divider, an I2C address) by name."""
        reg = self._reg(name)
        if reg.fields:
            raise RegisterError(f"{reg.name} has bit fields; use write()/modify() with names")
        if not 0 <= value <= 0xFF:
            raise RegisterError(f"{reg.name}: {value} is not a byte")
        self.port.write_byte(reg.addr, value)

    def modify(self, name: str, **fields: int) -> int:
        """Read-modify-write: only the named fields change; returns the written value."""
        reg = self._reg(name)
        value = reg.pack(self.port.read_byte(reg.addr) & 0xFF, **fields)
        self.port.write_byte(reg.addr, value)
        return value

    def read_block(self, name: str, length: int) -> bytes:
        reg = self._reg(name)
        return self.port.read_block(reg.addr, length)

    @contextlib.contextmanager
    def transaction(self) -> Iterator[None]:
        with self.port.transaction():
            yield
