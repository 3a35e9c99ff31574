"""IMU nodes on a serial link (USB CDC, UART, Bluetooth SPP): ``imu+serial://PORT?options``.

``PORT`` is a device path (``imu+serial:///dev/ttyACM0``) or any pyserial URL written in place
(``imu+serial://loop://``, ``imu+serial://spy:///dev/ttyACM0?file=/tmp/spy.txt``): it is handed
to ``serial.serial_for_url``. Query options read here (the rest go back to the pyserial URL):

``name`` segment / node name (default: the port's file name), ``baud`` (921600), ``node`` expected
node id (any), ``odr`` Hz, ``acc_fs`` g, ``gyro_fs`` deg/s (0 or absent: the node's default),
``spf`` samples per SAMPLE frame (3), ``sync`` SYNC period in s (0.5), ``coalesce`` s to wait
after a read before the next (0: off, the default; e.g. 0.03 handles ~2-3 SAMPLE frames per
wake-up, at up to that much more host latency). :meth:`SerialNodeDriver.set_demand` gives the
consumer the choice: coalesce while it does not need newer samples, read at once while it
does (the service: while a camera frame waits for the IMUs to pass its time).

Behaviour (see firmware_proto/PROTOCOL.md): ``open()`` opens the port, HELLO -> INFO (a node from
another protocol version raises :class:`~drivers.errors.DeviceMismatch` telling the user to
reflash it), a burst of SYNC exchanges, CONFIG -> ACK, then a reader thread streams. The thread
sends SYNC_REQ every 0.1 s for the first 5 s after each (re)connect and every ``sync`` s after,
fits the node clock (:class:`edge.clock.ClockSync`), counts sequence gaps as lost frames and
timestamp gaps as lost samples, detects node reboots (a new INFO ``boot_count``, or the sequence
restarting) and configures the node again, and on an unplug reports it and reconnects with
exponential backoff; samples already received stay queued for :meth:`read`.

Events (``poll_events()``): CONNECTED (data: the INFO fields), DISCONNECTED, REBOOT, DROPS (data:
``samples_lost``, ``t_first_ns`` / ``t_last_ns`` the host times of the first and last lost
sample, ``frames_lost`` the sequence gaps since the previous DROPS), CLOCK_FIT after every
exchange (data: ``exchange`` = :meth:`edge.clock.SyncExchange.to_dict`, ``fit`` =
:meth:`edge.clock.ClockFit.to_dict`), STATUS (the node's 1 Hz counters), ERROR (node ERROR
messages, refused configuration, version mismatch on a reconnect), INFO (another node, by serial
number or id, answers on the port after a replug: it gets a clock fit of its own).

``read(timeout)`` returns the :class:`edge.types.ImuSample` list that arrived (raw int16 counts and
SI values scaled with the scales of the latest INFO, :attr:`SerialNodeDriver.scales`;
``t_sample_ns`` from the clock fit; ``seq`` the sample's index since ``open()``, with the samples
known to be lost counted, so a jump in ``seq`` is a gap); it raises
:class:`~drivers.errors.DriverError` only when the node can never be used again (reflash needed)
and nothing is left to return. Thread-safe: one reader thread inside, ``read`` from any one other.
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import PurePosixPath
from typing import Any, Protocol
from urllib.parse import parse_qsl, urlencode

import numpy as np
import serial

from drivers.base import ImuDriver
from drivers.errors import DeviceMismatch, DeviceNotFound, DriverError
from edge.clock import ClockFit, ClockFitParams, ClockSync, SyncExchange
from edge.types import DriverEvent, EventKind, ImuSample, ImuScales
from firmware_proto.codec import Decoder, Message, encode, make
from firmware_proto.errors import VersionMismatch
from firmware_proto.messages import PROTOCOL_VERSION, MsgType

_OWN_KEYS = {"name", "baud", "node", "odr", "acc_fs", "gyro_fs", "spf", "sync", "coalesce"}


@dataclass(frozen=True, slots=True)
class SerialNodeParams:
    """Link and node configuration (see the module docstring for the URI form)."""

    port: str
    name: str
    baud: int = 921600
    node_id: int | None = None
    odr_hz: int = 0
    acc_fs_g: int = 0
    gyro_fs_dps: int = 0
    samples_per_frame: int = 3
    sync_period_s: float = 0.5
    sync_warmup_s: float = 5.0
    sync_warmup_period_s: float = 0.1
    sync_burst: int = 8
    handshake_timeout_s: float = 3.0
    retry_s: float = 0.5
    reconnect_min_s: float = 0.1
    reconnect_max_s: float = 2.0
    max_queue: int = 200_000
    #: After a read that got data, wait this long before the next one (unless a SYNC answer is
    #: due) so that a wake-up handles several SAMPLE frames (the per-wake cost: select, read,
    #: GIL hand-over, waking the reader). Adds up to this much to a sample's host latency, and
    #: so to the fused pose's (the bus waits for the IMU), hence off by default; t_sample_ns
    #: comes from the node clock, so it is unchanged either way.
    coalesce_s: float = 0.0
    #: How long after a SYNC_REQ its answer is read without coalescing (t4 must be prompt).
    sync_prompt_s: float = 0.05
    clock: ClockFitParams = field(default_factory=ClockFitParams)

    @classmethod
    def from_uri(cls, uri: str) -> SerialNodeParams:
        """Parse ``imu+serial://PORT?k=v``; raises DriverError naming a bad key or value."""
        prefix = "imu+serial://"
        if not uri.lower().startswith(prefix):
            raise DriverError(f"not an imu+serial:// URI: {uri!r}")
        rest = uri[len(prefix):]
        port, _, query = rest.partition("?")
        if not port:
            raise DriverError(f"{uri!r} names no port (e.g. imu+serial:///dev/ttyACM0)")
        own: dict[str, str] = {}
        other: list[tuple[str, str]] = []
        for k, v in parse_qsl(query, keep_blank_values=True):
            (own.__setitem__(k, v) if k in _OWN_KEYS else other.append((k, v)))
        if other:
            port += "?" + urlencode(other)
        name = own.get("name") or PurePosixPath(port.split("?")[0].rstrip("/")).name or "node"

        def num(key: str, default: float, conv: type = int) -> Any:
            if key not in own:
                return default
            try:
                return conv(own[key])
            except ValueError:
                raise DriverError(f"{uri!r}: {key}={own[key]!r} is not a number") from None

        p = cls(port=port, name=name, baud=num("baud", 921600),
                node_id=num("node", -1) if "node" in own else None, odr_hz=num("odr", 0),
                acc_fs_g=num("acc_fs", 0), gyro_fs_dps=num("gyro_fs", 0),
                samples_per_frame=num("spf", 3), sync_period_s=num("sync", 0.5, float),
                coalesce_s=num("coalesce", 0.0, float))
        p.validate(uri)
        return p

    def validate(self, where: str = "") -> None:
        """Raises DriverError naming the bad value and the accepted range."""
        w = f"{where}: " if where else ""
        if not 1 <= self.samples_per_frame <= 16:
            raise DriverError(f"{w}spf={self.samples_per_frame}; accepted 1..16")
        if self.baud <= 0:
            raise DriverError(f"{w}baud={self.baud} must be positive")
        if self.node_id is not None and not 0 <= self.node_id <= 255:
            raise DriverError(f"{w}node={self.node_id}; accepted 0..255")
        if not 0.0 <= self.coalesce_s <= 0.5:
            raise DriverError(f"{w}coalesce={self.coalesce_s}; accepted 0..0.5 s")
        if not 0.01 <= self.sync_period_s <= 60:
            raise DriverError(f"{w}sync={self.sync_period_s}; accepted 0.01..60 s")
        for key, v in (("odr", self.odr_hz), ("acc_fs", self.acc_fs_g),
                       ("gyro_fs", self.gyro_fs_dps)):
            if not 0 <= v <= 65535:
                raise DriverError(f"{w}{key}={v}; accepted 0..65535 (0 = node default)")


@dataclass(frozen=True, slots=True)
class NodeInfo:
    """What the node announced in its latest INFO (scales are LSB -> SI)."""

    node_id: int
    serial: int
    firmware: str
    boot_count: int
    chip: str
    acc_fs_g: float
    gyro_fs_dps: float
    acc_scale: float
    gyro_scale: float
    mag_scale: float
    temp_scale: float
    temp_offset: float
    odr_hz: float
    samples_per_frame: int

    @classmethod
    def from_message(cls, m: Message) -> NodeInfo:
        f = m.fields
        return cls(node_id=m.node, serial=int(f["serial"]),
                   firmware=f"{f['fw_major']}.{f['fw_minor']}.{f['fw_patch']}",
                   boot_count=int(f["boot_count"]), chip=str(f["chip"]),
                   acc_fs_g=float(f["acc_fs_g"]), gyro_fs_dps=float(f["gyro_fs_dps"]),
                   acc_scale=float(f["acc_scale"]), gyro_scale=float(f["gyro_scale"]),
                   mag_scale=float(f["mag_scale"]), temp_scale=float(f["temp_scale"]),
                   temp_offset=float(f["temp_offset"]), odr_hz=float(f["odr_hz"]),
                   samples_per_frame=int(f["samples_per_frame"]))


@dataclass(frozen=True, slots=True)
class SerialNodeStats:
    """Counters since ``open()`` (``decoder_errors`` by kind, see firmware_proto.errors;
    ``unsynced_samples``: dropped because no clock fit came for them, also in samples_lost)."""

    name: str
    connected: bool
    samples: int
    frames: int
    frames_lost: int
    samples_lost: int
    decoder_errors: dict[str, int]
    reconnects: int
    reboots: int
    sync_exchanges: int
    unsynced_samples: int
    node_status: dict[str, Any]
    info: NodeInfo | None
    fit: ClockFit | None


#: the least (and first) wake-up margin after the covering frame's last sample (see below), ns
_COVER_MARGIN_NS = 1_000_000
#: the covering-frame margin adapts (see :func:`next_cover_margin_ns`) up to this, ns
_COVER_MARGIN_MAX_NS = 5_000_000


def next_cover_margin_ns(margin_ns: int, covered: bool, late_ns: int | None = None) -> int:
    """The wake-up margin after a frame's last sample (:meth:`SerialNodeDriver.
    _wait_for_covering_frame`) after one try: a wake-up that did not find the needed samples was
    early (the frame's way over the link took longer than the margin: a busy host, a node whose
    writes lag its samples), so the margin grows by 1 ms, up to 5 ms; a wake-up that found them
    shrinks it by 0.1 ms, down to 1 ms. A fixed 1 ms margin read twice per need on a run where
    frames came 1-2 ms late (test_serial_node's coalescing test, once in a clean-clone CI run).

    ``late_ns``: the missed frame has since been read, this long after its last sample; the
    margin becomes at least that plus 0.5 ms (up to 5 ms), so one miss is enough to learn a
    slower link (1 ms steps took four misses, and reads, to learn 4 ms)."""
    if late_ns is not None:
        return min(_COVER_MARGIN_MAX_NS, max(margin_ns, late_ns + 500_000))
    if covered:
        return max(_COVER_MARGIN_NS, margin_ns - 100_000)
    return min(_COVER_MARGIN_MAX_NS, margin_ns + 1_000_000)


class Demand(Protocol):
    """What :meth:`SerialNodeDriver.set_demand` takes (edge.service.readers.ImuDemand)."""

    @property
    def until_ns(self) -> int: ...

    def wait(self, have_ns: int, timeout_s: float) -> bool: ...


class _Link(Exception):
    """Internal: the port went away."""


class SerialNodeDriver(ImuDriver):
    """One IMU node on one serial port. Construct with a URI (or ``params=``), then ``open()``.

    Raises from ``open()``: DeviceNotFound (port missing, or no answer to HELLO),
    DeviceMismatch (another protocol version: reflash; an unexpected node id; CONFIG refused).
    """

    schemes = ("imu+serial",)

    def __init__(self, uri: str, params: SerialNodeParams | None = None) -> None:
        super().__init__(uri)
        self.params = params or SerialNodeParams.from_uri(uri)
        self.name = self.params.name
        self.clock = ClockSync(self.params.clock)
        self._decoder = Decoder()
        self._ser: Any = None
        self._fd: int | None = None  # the OS descriptor when the port is a plain POSIX serial
        self._seq = 0
        self._sync_prompt_until = 0  # monotonic ns: read promptly until then (a SYNC is out)
        self._coalesce_s = self.params.coalesce_s
        self._si_scale: np.ndarray | None = None  # (9,) LSB -> SI for acc|gyro|mag columns
        self._si_scale_of: NodeInfo | None = None
        self._cond = threading.Condition()
        self._queue: deque[ImuSample] = deque()
        self._stop = threading.Event()
        self._demand: Demand | None = None  # see set_demand
        self._sink: Callable[[list[ImuSample]], None] | None = None  # see set_sink
        self._sink_failed = False
        self._have_ns = -(1 << 62)  # t_sample_ns of the newest sample queued
        self._cover_margin_ns = _COVER_MARGIN_NS  # see next_cover_margin_ns
        self._cover_until: int | None = None  # the samples a covering-frame sleep waited for
        self._cover_last_ns = 0  # when that sleep's covering frame's last sample was measured
        self._cover_missed: tuple[int, int] | None = None  # (until, last_ns) of a missed frame
        self._thread: threading.Thread | None = None
        self._fatal: DriverError | None = None
        self._info: NodeInfo | None = None
        self._node_status: dict[str, Any] = {}
        # handshake state
        self._got_info = False
        self._ack: tuple[int, bool, str] | None = None  # (seq, accepted, detail)
        self._sync_out: dict[int, int] = {}
        # sequence / drop tracking
        self._last_seq: int | None = None
        self._last_t_us: int | None = None
        self._need_config = False
        self._reboot_unconfirmed = False
        self._sample_seq = -1  # per-sample index since open(), lost samples included
        self._frames_lost_pending = 0
        self._held: deque[tuple[Message, int]] = deque()  # SAMPLE frames waiting for a fit
        self._held_max = 4000
        self._connected_at = 0
        self._next_sync = 0
        self._last_vm: VersionMismatch | None = None
        # counters
        self._n = {"samples": 0, "frames": 0, "frames_lost": 0, "samples_lost": 0,
                   "reconnects": 0, "reboots": 0, "sync": 0, "unsynced": 0}
        self._connected = False

    # -- public ---------------------------------------------------------------------------------
    @property
    def info(self) -> str:
        i = self._info
        if i is None:
            return f"{self.name}: serial node on {self.params.port} (not connected)"
        return (f"{self.name}: {i.chip} node #{i.serial:08X} id {i.node_id} fw {i.firmware} on "
                f"{self.params.port}, {i.odr_hz:g} Hz, protocol {PROTOCOL_VERSION:#06x}")

    @property
    def node_info(self) -> NodeInfo | None:
        return self._info

    @property
    def scales(self) -> ImuScales | None:
        """The ranges, LSB-to-SI scales and rate of the latest INFO (None before the first)."""
        i = self._info
        if i is None:
            return None
        return ImuScales(chip=i.chip, acc_fs_g=i.acc_fs_g, gyro_fs_dps=i.gyro_fs_dps,
                         acc_mps2_per_lsb=i.acc_scale, gyro_rps_per_lsb=i.gyro_scale,
                         mag_ut_per_lsb=i.mag_scale, odr_hz=i.odr_hz)

    def set_demand(self, demand: Demand, coalesce_s: float) -> None:
        """Coalesce reads (handle several SAMPLE frames per wake-up: the per-wake cost is most
        of this driver's CPU) for up to ``coalesce_s`` (0..0.5 s) after each read, unless the
        consumer needs samples newer than those queued: ``demand.wait(have_ns, timeout_s)``
        returns at once then, or as soon as it does (the service's
        :class:`edge.service.readers.ImuDemand`: while a camera frame waits for the IMUs to
        pass its time). A SYNC answer due is read promptly either way. A ``coalesce`` in the
        URI wins over ``coalesce_s``. Call before or after ``open()``. Raises DriverError on
        a bad value."""
        if not 0.0 <= coalesce_s <= 0.5:
            raise DriverError(f"{self.name}: coalesce {coalesce_s} s; accepted 0..0.5 s")
        if "coalesce=" not in self.uri:
            self._coalesce_s = float(coalesce_s)
        self._demand = demand

    def set_sink(self, sink: Callable[[list[ImuSample]], None] | None) -> None:
        """Hand the samples of each read (one or more SAMPLE frames) to ``sink`` from the
        driver's own thread, in order, instead of queueing them for :meth:`read` (None: back
        to the queue). Saves the consumer a thread wake-up and a hand-over per frame; ``read``
        then returns only what was queued before (or after a sink that raised: those samples
        are queued and the sink is not called again, with an ERROR event) and still raises the
        fatal errors. ``sink`` must be thread-safe and quick."""
        self._sink = sink
        self._sink_failed = False

    def stats(self) -> SerialNodeStats:
        n = self._n
        return SerialNodeStats(
            name=self.name, connected=self._connected, samples=n["samples"], frames=n["frames"],
            frames_lost=n["frames_lost"], samples_lost=n["samples_lost"],
            decoder_errors=dict(self._decoder.errors), reconnects=n["reconnects"],
            reboots=n["reboots"], sync_exchanges=n["sync"], unsynced_samples=n["unsynced"],
            node_status=dict(self._node_status), info=self._info, fit=self.clock.fit)

    # -- Driver hooks ---------------------------------------------------------------------------
    def _open(self) -> None:
        self._connect()
        self._thread = threading.Thread(target=self._run, name=f"serial-node-{self.name}",
                                        daemon=True)
        self._thread.start()

    def _read(self, timeout: float) -> list[ImuSample]:
        with self._cond:
            if not self._queue and self._fatal is None:
                self._cond.wait(timeout)
            out = list(self._queue)
            self._queue.clear()
        if not out and self._fatal is not None:
            raise self._fatal
        return out

    def _close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        ser = self._ser
        if ser is not None:
            try:
                self._send_config(streaming=False)
            except _Link:
                pass
        self._drop_port()

    # -- link -----------------------------------------------------------------------------------
    def _event(self, kind: EventKind, message: str, **data: Any) -> None:
        self._emit(DriverEvent(self.name, kind, time.monotonic_ns(), message, data))

    def _drop_port(self) -> None:
        ser, self._ser = self._ser, None
        self._fd = None
        self._connected = False
        if ser is not None:
            try:
                ser.close()
            except Exception:  # a vanished device may fail to close; nothing left to do
                pass

    def _write(self, kind: str, **fields: Any) -> int:
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFFFF
        # 0xFF addresses whichever node is there until its INFO names it (and HELLO always, unless
        # the URI names the node: after a reconnect another node may be on the port)
        node = self._info.node_id if self._info and kind != "HELLO" else self.params.node_id
        frame = encode(make(kind, node=0xFF if node is None else node, seq=seq, **fields))
        try:
            self._ser.write(frame)
        except (serial.SerialException, OSError, AttributeError) as exc:
            raise _Link(str(exc)) from exc
        return seq

    def _pump(self, wait_s: float = 0.01) -> bool:
        """Read what is there (waiting up to ``wait_s`` for the first byte) and handle it;
        True when bytes came. A plain POSIX port is read straight from its descriptor (one
        select and one read of everything buffered: pyserial's read(1) + in_waiting + read(n)
        costs two selects, an ioctl and its timeout objects per wake-up); any other pyserial
        port (loop://, spy://, rfc2217://...) through pyserial with its fixed 10 ms timeout
        (changing that is a tcsetattr per call on Linux)."""
        ser = self._ser
        if ser is None:
            raise _Link("port closed")
        fd = self._fd
        try:
            if fd is not None:
                ready, _, _ = select.select((fd,), (), (), max(wait_s, 0.0))
                if not ready:
                    return False
                data = os.read(fd, 65536)
                if not data:  # readable but empty: the device went away (as pyserial says)
                    raise _Link("device reports readiness to read but returned no data")
            else:
                data = ser.read(1)
                if data:
                    waiting = ser.in_waiting
                    if waiting:
                        data += ser.read(waiting)
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            raise _Link(str(exc)) from exc
        if not data:
            return False
        t_recv = time.monotonic_ns()
        # Runs of SAMPLE frames that continue the sequence, with scales and a clock fit there
        # and nothing held, are handled in one pass (one array for their SI values and times,
        # one hand-over): the same order and values as frame by frame, since such a frame
        # changes no state but the sequence; any other message ends the run first.
        run: list[Message] = []
        sample_t = MsgType.SAMPLE
        for msg in self._decoder.feed(data):
            last = self._last_seq
            if (msg.type is sample_t and last is not None and msg.seq == (last + 1) & 0xFFFF
                    and self._info is not None and self.clock.fit is not None
                    and not self._held):
                self._n["frames"] += 1
                self._last_seq = msg.seq
                run.append(msg)
                continue
            if run:
                self._emit_samples(run, t_recv)
                run = []
            self._on_message(msg, t_recv)
        if run:
            self._emit_samples(run, t_recv)
        vm = self._decoder.last_version_mismatch
        if vm is not None and vm is not self._last_vm:
            self._last_vm = vm
            if self._info is None or not self._got_info:
                raise self._mismatch(vm) from vm
        return True

    def _mismatch(self, vm: VersionMismatch) -> DeviceMismatch:
        return DeviceMismatch(
            f"{self.name}: the node on {self.params.port} speaks wire protocol version "
            f"{vm.got:#06x}, this host speaks {vm.expected:#06x}. Reflash the node with the "
            "firmware built from this kinefuse release (firmware_proto/c, see PROTOCOL.md).")

    def _until(self, cond: Any, timeout_s: float, resend: Any) -> bool:
        """Pump until ``cond()``; call ``resend()`` every retry_s; False on timeout."""
        deadline = time.monotonic() + timeout_s
        next_try = 0.0
        while not cond():
            now = time.monotonic()
            if now >= deadline:
                return False
            if now >= next_try:
                resend()
                next_try = now + self.params.retry_s
            self._pump()
        return True

    def _connect(self) -> None:
        """Open the port and run the handshake. Raises DeviceNotFound / DeviceMismatch."""
        p = self.params
        # A device path is locked (flock) so that a second reader (another service instance, a
        # serial console) fails clearly instead of both getting half of the bytes.
        extra = {} if "://" in p.port else {"exclusive": True}
        try:
            self._ser = serial.serial_for_url(p.port, baudrate=p.baud, timeout=0.01, **extra)
        except (serial.SerialException, OSError, ValueError) as exc:
            hint = (" (is another program using it? e.g. a second kinefuse or a serial console)"
                    if "lock" in str(exc).lower() else "")
            raise DeviceNotFound(f"{self.name}: cannot open {p.port}: {exc}{hint}") from exc
        # exactly pyserial's POSIX class: wrappers (spy://) must see every byte themselves
        self._fd = self._ser.fileno() if type(self._ser) is serial.Serial and hasattr(
            self._ser, "fileno") else None
        self._decoder.reset()
        self._last_vm = self._decoder.last_version_mismatch
        try:
            self._got_info = False
            ok = self._until(lambda: self._got_info, p.handshake_timeout_s,
                             lambda: self._write("HELLO", host_version=PROTOCOL_VERSION))
            if not ok:
                raise DeviceNotFound(
                    f"{self.name}: no INFO from {p.port} within {p.handshake_timeout_s:g} s "
                    f"after HELLO (is it a kinefuse node? baud {p.baud}?)")
            assert self._info is not None
            if p.node_id is not None and self._info.node_id != p.node_id:
                raise DeviceMismatch(f"{self.name}: {p.port} is node {self._info.node_id}, "
                                     f"expected node {p.node_id}")
            self._configure()
        except _Link as exc:
            self._drop_port()
            raise DeviceNotFound(f"{self.name}: {p.port} went away during the handshake: "
                                 f"{exc}") from exc
        except DriverError:
            self._drop_port()
            raise
        self._connected = True
        self._connected_at = time.monotonic_ns()
        self._next_sync = 0
        self._event(EventKind.CONNECTED, self.info, **_info_dict(self._info))

    def _send_config(self, streaming: bool) -> int:
        p = self.params
        return self._write("CONFIG", odr_hz=p.odr_hz, acc_fs_g=p.acc_fs_g,
                           gyro_fs_dps=p.gyro_fs_dps, samples_per_frame=p.samples_per_frame,
                           streaming=int(streaming))

    def _configure(self) -> None:
        """Sync burst, then CONFIG until ACKed. Raises DeviceMismatch when refused."""
        p = self.params
        for _ in range(p.sync_burst):
            self._send_sync()
            self._pump()
        sent: list[int] = []
        self._ack = None

        def resend() -> None:
            sent.append(self._send_config(streaming=True))

        ok = self._until(lambda: self._ack is not None and self._ack[0] in sent,
                         p.handshake_timeout_s, resend)
        if not ok:
            raise DeviceNotFound(f"{self.name}: no ACK to CONFIG from {p.port} within "
                                 f"{p.handshake_timeout_s:g} s")
        assert self._ack is not None
        if not self._ack[1]:
            raise DeviceMismatch(f"{self.name}: the node refused the configuration "
                                 f"({self._ack[2]}); check odr/acc_fs/gyro_fs/spf in {self.uri}")
        self._need_config = False

    def _send_sync(self) -> None:
        t1 = time.monotonic_ns()
        self._sync_out[t1] = t1
        self._sync_prompt_until = t1 + int(self.params.sync_prompt_s * 1e9)
        self._write("SYNC_REQ", host_t1_ns=t1)
        stale = t1 - 2_000_000_000
        for k in [k for k in self._sync_out if k < stale]:
            del self._sync_out[k]

    # -- messages -------------------------------------------------------------------------------
    def _on_message(self, m: Message, t_recv: int) -> None:
        self._n["frames"] += 1
        t = m.type
        if t == MsgType.INFO and self._info is not None and (
                (m.fields["boot_count"], m.fields["serial"], m.node)
                != (self._info.boot_count, self._info.serial, self._info.node_id)):
            self._last_seq = None  # a new boot, or another node: its own sequence, not a gap
        self._track_seq(m)
        if t == MsgType.SAMPLE:
            self._on_samples(m, t_recv)
        elif t == MsgType.SYNC_RESP:
            t1 = int(m.fields["host_t1_ns"])
            if self._sync_out.pop(t1, None) is None:
                return  # an answer to a request from before a reconnect or reboot
            boot = self._info.boot_count if self._info else 0
            ex = SyncExchange(boot, t1, int(m.fields["node_t2_us"]), int(m.fields["node_t3_us"]),
                              t_recv)
            if not self._sync_out or max(self._sync_out) < t1:
                self._sync_prompt_until = 0  # the newest request answered: coalescing resumes
            fit = self.clock.add(ex)
            self._n["sync"] += 1
            self._event(EventKind.CLOCK_FIT, "sync exchange", exchange=ex.to_dict(),
                        fit=fit.to_dict() if fit else None)
            if self._held and fit is not None and self._info is not None:
                held, self._held = self._held, deque()
                for hm, ht in held:
                    self._on_samples(hm, ht)
        elif t == MsgType.INFO:
            info = NodeInfo.from_message(m)
            old = self._info
            self._info = info
            self._got_info = True
            if old is not None and (info.serial, info.node_id) != (old.serial, old.node_id):
                self._on_new_node(old, info)
            elif old is not None and info.boot_count != old.boot_count:
                if self._reboot_unconfirmed:  # already handled when the sequence restarted
                    self.clock.reset(info.boot_count)
                else:
                    self._on_reboot(f"boot count {old.boot_count} -> {info.boot_count}")
            elif old is not None and not m.fields["streaming"] and self._connected:
                self._need_config = True  # not streaming although configured
            self._reboot_unconfirmed = False
        elif t in (MsgType.ACK, MsgType.NACK):
            if m.fields["ack_type"] == MsgType.CONFIG:
                ok = t == MsgType.ACK
                detail = "" if ok else f"reason {m.fields['reason']}: {m.fields['detail']}"
                self._ack = (int(m.fields["ack_seq"]), ok, detail)
                if not ok:
                    self._event(EventKind.ERROR, f"CONFIG refused: {detail}")
        elif t == MsgType.STATUS:
            self._node_status = dict(m.fields)
            self._event(EventKind.STATUS, "node status", **m.fields)
        elif t == MsgType.ERROR:
            self._event(EventKind.ERROR, f"node error {m.fields['code']}: {m.fields['text']}",
                        **m.fields)

    def _on_new_node(self, old: NodeInfo, new: NodeInfo) -> None:
        """Another node answers on this port (swapped on the strap): its own clock and crystal."""
        self.clock = ClockSync(self.params.clock)
        self._held.clear()
        self._sync_out.clear()
        self._last_seq = None
        self._last_t_us = None
        self._reboot_unconfirmed = False
        self._connected_at = time.monotonic_ns()
        self._event(EventKind.INFO, f"{self.name}: node #{new.serial:08X} (id {new.node_id}) now "
                    f"answers on {self.params.port}, was #{old.serial:08X} (id {old.node_id})",
                    old_serial=old.serial, serial=new.serial, node_id=new.node_id)

    def _on_reboot(self, why: str) -> None:
        self._n["reboots"] += 1
        boot = self._info.boot_count if self._info else 0
        for hm, _ in self._held:  # held for a clock fit of the old boot that never came
            self._n["unsynced"] += len(hm.items)
            self._n["samples_lost"] += len(hm.items)
        self._held.clear()
        self.clock.reset(boot)
        self._sync_out.clear()
        self._last_seq = None
        self._last_t_us = None
        self._need_config = True
        self._connected_at = time.monotonic_ns()  # fast syncs again
        self._event(EventKind.REBOOT, f"{self.name} rebooted ({why}); configuring it again",
                    boot_count=boot)

    def _track_seq(self, m: Message) -> None:
        last = self._last_seq
        self._last_seq = m.seq
        if last is None:
            return
        gap = (m.seq - last - 1) & 0xFFFF
        if gap == 0:
            return
        if gap < 0x8000:
            self._n["frames_lost"] += gap
            self._frames_lost_pending += gap  # reported with the sample gap they cause
        elif m.seq < 64 and not self._reboot_unconfirmed:
            # The sequence restarted: the node rebooted (its boot INFO may be lost, or it keeps
            # no boot counter). Handle it now and ask for the INFO with the new scales.
            self._on_reboot(f"sequence restarted at {m.seq} after {last}")
            self._last_seq = m.seq
            self._reboot_unconfirmed = True
            try:
                self._write("HELLO", host_version=PROTOCOL_VERSION)
            except _Link:
                pass

    def _on_samples(self, m: Message, t_recv: int) -> None:
        info = self._info
        fit = self.clock.fit
        if info is None or fit is None:
            # No scales or no clock fit yet (a node that streams before the handshake ends, or
            # lost SYNC responses): hold the frames until both exist, within a bound.
            self._held.append((m, t_recv))
            if len(self._held) > self._held_max:
                old, old_recv = self._held.popleft()
                self._n["unsynced"] += len(old.items)
                self._n["samples_lost"] += len(old.items)
                self._event(EventKind.DROPS, f"{self.name}: {len(old.items)} sample(s) dropped: "
                            "no clock fit for them", samples_lost=len(old.items),
                            t_first_ns=old_recv, t_last_ns=old_recv)
            return
        if self._held:
            held, self._held = self._held, deque()
            for hm, ht in held:
                self._on_samples(hm, ht)
        self._emit_samples((m,), t_recv)

    def _emit_samples(self, frames: Any, t_recv: int) -> None:
        """The samples of consecutive SAMPLE frames (all received at ``t_recv``): SI values and
        host times for all of them at once, drops from timestamp gaps, then the hand-over.
        Needs ``self._info`` and a clock fit."""
        info = self._info
        fit = self.clock.fit
        assert info is not None and fit is not None
        period_us = 1e6 / info.odr_hz if info.odr_hz > 0 else 0.0
        scale = self._si_scale
        if scale is None or self._si_scale_of is not info:
            scale = self._si_scale = np.repeat(np.array(
                (info.acc_scale, info.gyro_scale, info.mag_scale), np.float64), 3)
            self._si_scale_of = info
        items = frames[0].items if len(frames) == 1 else [
            it for f in frames for it in f.items]
        # One int64 array of the records: SI values (the same float64 products as per sample;
        # each sample gets row views: (3, 3) rows acc | gyro | mag), the temperature, and the
        # host times: fit.map_u32 (unwrap near the reference, then the line) vectorised, exact
        # as the scalar form (|node us - ref| < 2**31 is exact in float64; np.rint rounds half
        # to even as round() does).
        arr = np.array(items, np.int64)
        si = (arr[:, 1:10] * scale).reshape(-1, 3, 3)
        ref_us, host_ref, slope = fit.node_ref_us, fit.host_ref_ns, fit.slope_ns_per_us
        half, u32 = 1 << 31, 1 << 32
        host_ns = (np.rint(slope * (((arr[:, 0] - ref_us + half) % u32) - half)).astype(
            np.int64) + host_ref).tolist()
        temps = (arr[:, 10] * info.temp_scale + info.temp_offset).tolist()
        name = self.name
        out = []
        seq, last_t = self._sample_seq, self._last_t_us  # locals in the loop, stored after it
        gap_us = 1.5 * period_us if period_us > 0 else float(u32)  # no rate: no gap check
        for it, (acc, gyro, mag), t_ns, temp in zip(items, si, host_ns, temps, strict=True):
            t_us = it[0]
            if last_t is not None:
                dt = (t_us - last_t) % u32
                if gap_us < dt < half:
                    lost = round(dt / period_us) - 1
                    if lost > 0:
                        self._n["samples_lost"] += lost
                        seq += lost
                        self._event(
                            EventKind.DROPS, f"{name}: {lost} sample(s) lost on the link",
                            samples_lost=lost, frames_lost=self._frames_lost_pending,
                            t_first_ns=fit.map_u32(round(last_t + period_us) % u32),
                            t_last_ns=fit.map_u32(round(t_us - period_us) % u32))
                        self._frames_lost_pending = 0
            last_t = t_us
            seq += 1
            out.append(ImuSample(name, seq, t_us, t_ns, t_recv, it[1:4], it[4:7], it[7:10],
                                 acc, gyro, mag, temp, it[11]))
        self._sample_seq, self._last_t_us = seq, last_t
        self._n["samples"] += len(out)
        if out:
            self._have_ns = out[-1].t_sample_ns
        sink = self._sink
        if sink is not None and not self._sink_failed and out:
            try:
                sink(out)
                return
            except Exception as exc:  # noqa: BLE001 - the consumer's bug: keep the samples
                self._sink_failed = True
                self._event(EventKind.ERROR, f"{self.name}: sample sink failed "
                            f"({type(exc).__name__}: {exc}); queueing for read() instead")
        with self._cond:
            self._queue.extend(out)
            excess = len(self._queue) - self.params.max_queue
            dropped = [self._queue.popleft() for _ in range(max(0, excess))]
            self._cond.notify_all()
        if dropped:  # nobody reads: keep the newest, report the rest
            self._n["samples_lost"] += len(dropped)
            self._event(EventKind.DROPS, f"{self.name}: {len(dropped)} sample(s) dropped: "
                        "the host does not read fast enough", samples_lost=len(dropped),
                        t_first_ns=dropped[0].t_sample_ns, t_last_ns=dropped[-1].t_sample_ns)

    # -- reader thread --------------------------------------------------------------------------
    def _run(self) -> None:
        backoff = self.params.reconnect_min_s
        while not self._stop.is_set():
            if self._ser is None:
                if self._stop.wait(backoff):
                    break
                try:
                    self._connect()
                except DeviceMismatch as exc:
                    self._event(EventKind.ERROR, str(exc))
                    if "protocol version" in str(exc):
                        with self._cond:
                            self._fatal = exc
                            self._cond.notify_all()
                    backoff = self.params.reconnect_max_s
                    continue
                except DriverError:
                    backoff = min(self.params.reconnect_max_s, backoff * 2)
                    continue
                self._n["reconnects"] += 1
                with self._cond:
                    self._fatal = None
                backoff = self.params.reconnect_min_s
                continue
            try:
                self._step()
            except _Link as exc:
                self._drop_port()
                self._event(EventKind.DISCONNECTED,
                            f"{self.name}: lost {self.params.port} ({exc}); reconnecting")
            except DriverError as exc:
                self._drop_port()
                self._event(EventKind.ERROR, f"{self.name}: {exc}; reconnecting")

    def _step(self) -> None:
        p = self.params
        now = time.monotonic_ns()
        if self._need_config:
            self._configure()
        if now >= self._next_sync:
            warm = now - self._connected_at < p.sync_warmup_s * 1e9
            period = p.sync_warmup_period_s if warm else p.sync_period_s
            self._next_sync = now + int(period * 1e9)
            self._send_sync()
        # wait for bytes until the next SYNC_REQ is due (at most 50 ms: close() stays prompt)
        wait = min(0.05, (self._next_sync - time.monotonic_ns()) / 1e9)
        coalesce = self._coalesce_s
        got = self._pump(wait)
        if got and self._cover_missed is not None and self._have_ns >= self._cover_missed[0]:
            # the frame an earlier wake-up missed has come: learn how late it was
            self._cover_margin_ns = next_cover_margin_ns(
                self._cover_margin_ns, True, time.monotonic_ns() - self._cover_missed[1])
            self._cover_missed = self._cover_until = None
        elif self._cover_until is not None:  # the read after a covering-frame sleep
            covered = self._have_ns >= self._cover_until
            self._cover_margin_ns = next_cover_margin_ns(self._cover_margin_ns, covered)
            if not covered:
                self._cover_missed = (self._cover_until, self._cover_last_ns)
            self._cover_until = None
        if got and coalesce > 0 and time.monotonic_ns() >= \
                self._sync_prompt_until and not self._need_config:
            wait = min(coalesce, max(0.0, (self._next_sync - now) / 1e9))
            if self._demand is not None:  # ends early when newer samples are needed
                if self._demand.wait(self._have_ns, wait):
                    self._wait_for_covering_frame(self._demand.until_ns)
            else:
                self._stop.wait(wait)

    def _wait_for_covering_frame(self, until_ns: int) -> None:
        """Samples up to ``until_ns`` are needed: sleep until about when the SAMPLE frame
        holding them can arrive, so one read takes it together with the frames buffered
        meanwhile (instead of one read for those now and another for it). A frame cannot
        arrive before its last sample is measured: with ``spf`` samples at ``odr`` after the
        newest sample handed on, that is a whole number of frame periods later; the wake-up is
        a margin after it (the frame's way over the link, 1-5 ms, adapted by
        :func:`next_cover_margin_ns`; a wake-up before it would read only the buffered frames,
        select() returning at once for them), never more than a frame period plus the margin
        away, and not while a SYNC answer is due. At most the margin is added to the samples'
        delivery when the link is faster."""
        info = self._info
        if info is None or info.odr_hz <= 0 or info.samples_per_frame < 1:
            return
        frame_ns = info.samples_per_frame * 1e9 / info.odr_hz
        ahead = until_ns - self._have_ns
        if ahead <= 0:
            return
        last_ns = self._have_ns + math.ceil(ahead / frame_ns) * frame_ns
        now = time.monotonic_ns()
        margin = self._cover_margin_ns
        delay_ns = last_ns + margin - now
        if 0 < delay_ns <= frame_ns + margin and now >= self._sync_prompt_until:
            # a plain sleep: at most a frame period plus the margin, so close() stays prompt,
            # and a third cheaper in CPU than Event.wait (no lock made, taken and released)
            time.sleep(delay_ns / 1e9)
            self._cover_until = until_ns
            self._cover_last_ns = int(last_ns)


def _info_dict(info: NodeInfo) -> dict[str, Any]:
    return {k: getattr(info, k) for k in NodeInfo.__dataclass_fields__}


__all__ = ["NodeInfo", "SerialNodeDriver", "SerialNodeParams", "SerialNodeStats"]
