"""A virtual IMU node that speaks the wire protocol over a pseudo-terminal (``os.openpty``).

The host opens ``node.port`` (a symlink to the pty's slave side, like udev's
``/dev/serial/by-id`` links) with the real serial driver, e.g.
``SerialNodeDriver(node.uri)``; the node answers HELLO with INFO, obeys CONFIG, answers SYNC_REQ
and streams SAMPLE frames in real time from whatever raw samples it is given:

- a :class:`~edge.types.RawImuBlock` (e.g. one node's block from the simulated rig), an iterable
  of blocks, or a callable ``source(t_from_ns, t_to_ns) -> RawImuBlock`` returning the samples
  with ``t_from_ns <= t_true_ns < t_to_ns`` (:class:`SyntheticMotion` is one).
- ``t_true_ns`` is the source's ideal clock; the node maps it to real time (``t_true_ns = 0`` is
  the moment :meth:`VirtualNode.start` runs, so a sample is sent once its time has come) and
  stamps each sample with its own imperfect clock
  (:class:`~drivers.sim.node_clock.NodeClock`: offset, skew, timestamp jitter).

Faults, injectable at construction (:class:`NodeFaults`) or at any time from another thread:
frame loss (:meth:`VirtualNode.set_faults`), bit flips (corruption), extra random delay on the
sync path (link jitter), :meth:`VirtualNode.reboot` (sequence, clock and configuration reset,
unsolicited INFO, no streaming until configured again) and :meth:`VirtualNode.unplug` (the pty
disappears; a new one appears behind the same symlink after the given time; samples produced
meanwhile are lost). A node can pretend to be from another protocol version.

Ground truth for tests and demos: :meth:`VirtualNode.true_host_ns` (the host time at which the
node clock of a given boot read a value), :attr:`VirtualNode.counters` (frames sent, lost,
corrupted, samples lost while unplugged, ...). ``icm20948_scales(acc_fs_g, gyro_fs_dps, odr_hz)``
gives the ImuScales an ICM-20948 node announces.

Not simulated: baud-rate limits (a pty moves bytes as fast as the host reads them), a full node
TX buffer beyond the pty's own (writes that would block are dropped and counted), the chip's
FIFO, battery discharge.
"""

from __future__ import annotations

import errno
import heapq
import itertools
import math
import os
import select
import tempfile
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.sim.node_clock import NodeClock, NodeClockParams
from edge import quat
from edge.types import ImuScales, RawImuBlock, SampleFlags
from firmware_proto.codec import Decoder, Message, encode, make
from firmware_proto.messages import PROTOCOL_VERSION, MsgType

STANDARD_G = 9.80665
#: ICM-20948 sensitivities (datasheet DS-000189, tables 1-2): LSB per g / per deg/s.
ACC_LSB_PER_G = {2: 16384.0, 4: 8192.0, 8: 4096.0, 16: 2048.0}
GYRO_LSB_PER_DPS = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}
MAG_UT_PER_LSB = 0.15  # AK09916
TEMP_LSB_PER_C = 333.87  # ICM-20948: temp_c = raw / 333.87 + 21 (room-temperature offset 0)
TEMP_OFFSET_C = 21.0

Source = Callable[[int, int], RawImuBlock]


def icm20948_scales(acc_fs_g: int = 8, gyro_fs_dps: int = 2000, odr_hz: float = 225.0) -> ImuScales:
    """The ImuScales an ICM-20948 node announces at the given ranges."""
    return ImuScales(chip="ICM-20948", acc_fs_g=float(acc_fs_g), gyro_fs_dps=float(gyro_fs_dps),
                     acc_mps2_per_lsb=STANDARD_G / ACC_LSB_PER_G[acc_fs_g],
                     gyro_rps_per_lsb=math.radians(1.0) / GYRO_LSB_PER_DPS[gyro_fs_dps],
                     mag_ut_per_lsb=MAG_UT_PER_LSB, odr_hz=odr_hz)


@dataclass(frozen=True, slots=True)
class NodeFaults:
    """loss_prob / corrupt_prob: per outgoing frame, drop it / flip one random bit in it;
    sync_jitter_us: mean of an extra exponential delay per direction on the sync path."""

    loss_prob: float = 0.0
    corrupt_prob: float = 0.0
    sync_jitter_us: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss_prob", "corrupt_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be within 0..1, got {v}")
        if self.sync_jitter_us < 0:
            raise ValueError(f"sync_jitter_us must be >= 0, got {self.sync_jitter_us}")


@dataclass(frozen=True, slots=True)
class VirtualNodeParams:
    """Identity, clock and behaviour of one virtual node."""

    name: str = "node"
    node_id: int = 1
    serial: int = 0x4B460001
    firmware: tuple[int, int, int] = (1, 0, 0)
    clock: NodeClockParams = field(default_factory=NodeClockParams)
    faults: NodeFaults = field(default_factory=NodeFaults)
    samples_per_frame: int = 3
    status_period_s: float = 1.0
    battery_mv: int = 3900
    protocol_version: int = PROTOCOL_VERSION
    boot_count: int = 1
    #: False: a node without a boot counter (INFO always reports ``boot_count``)
    persistent_boot_count: bool = True
    seed: int = 0


@dataclass
class NodeCounters:
    """What the node did (ground truth for tests and the demo)."""

    frames_sent: int = 0
    samples_sent: int = 0
    frames_lost_injected: int = 0
    frames_corrupted: int = 0
    samples_lost_injected: int = 0
    samples_lost_unplugged: int = 0
    samples_lost_tx_full: int = 0
    frames_lost_tx_full: int = 0
    host_frames: int = 0
    host_errors: int = 0
    reboots: int = 0
    unplugs: int = 0


class SyntheticMotion:
    """A simple smooth 3-D motion of one sensor, as raw ICM-20948 counts (callable source).

    The orientation is ``from_rotvec(theta(t))`` with sinusoids of 0.2-0.7 Hz and up to ~1 rad per
    axis; gyro = body rate (finite difference of the orientation), acc = R^T (0, 0, 9.81) (no
    linear acceleration), mag = R^T of a 50 uT field pointing north and down; white noise.
    """

    def __init__(self, odr_hz: float = 225.0, seed: int = 0, acc_fs_g: int = 8,
                 gyro_fs_dps: int = 2000) -> None:
        self.odr_hz = odr_hz
        self.scales = icm20948_scales(acc_fs_g, gyro_fs_dps, odr_hz)
        rng = np.random.default_rng(seed)
        self._amp = rng.uniform(0.3, 1.0, 3)
        self._freq = rng.uniform(0.2, 0.7, 3)
        self._phase = rng.uniform(0, 2 * np.pi, 3)
        self._rng = rng
        self._period_ns = 1e9 / odr_hz

    def _q(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        rv = self._amp * np.sin(2 * np.pi * self._freq * t_s[:, None] + self._phase)
        return quat.from_rotvec(rv)

    def __call__(self, t_from_ns: int, t_to_ns: int) -> RawImuBlock:
        k0 = math.ceil(t_from_ns / self._period_ns)
        k1 = math.ceil(t_to_ns / self._period_ns)
        t_ns = np.round(np.arange(k0, max(k0, k1)) * self._period_ns).astype(np.int64)
        n = len(t_ns)
        t_s = t_ns / 1e9
        dt = 1e-4
        q0, q1 = self._q(t_s), self._q(t_s + dt)
        gyro = quat.to_rotvec(quat.mul(quat.conj(q0), q1)) / dt
        acc = quat.rotate_inv(q0, np.array([0.0, 0.0, 9.81]))
        mag = quat.rotate_inv(q0, np.array([0.0, 20.0, -45.8]))
        sc = self.scales
        acc_c = acc / sc.acc_mps2_per_lsb + self._rng.normal(0, 4.0, (n, 3))
        gyro_c = gyro / sc.gyro_rps_per_lsb + self._rng.normal(0, 1.0, (n, 3))
        mag_c = mag / sc.mag_ut_per_lsb + self._rng.normal(0, 2.0, (n, 3))
        flags = np.zeros(n, np.uint8)
        flags[(np.abs(acc_c) > 32767).any(axis=1)] |= int(SampleFlags.ACC_CLIPPED)
        flags[(np.abs(gyro_c) > 32767).any(axis=1)] |= int(SampleFlags.GYRO_CLIPPED)

        def i16(x: NDArray[np.float64]) -> NDArray[np.int16]:
            return np.clip(np.round(x), -32768, 32767).astype(np.int16)

        return RawImuBlock(t_true_ns=t_ns, acc=i16(acc_c), gyro=i16(gyro_c), mag=i16(mag_c),
                           temp_c=np.full(n, 31.5) + 0.01 * self._rng.normal(size=n),
                           flags=flags)


def _as_source(src: RawImuBlock | Iterable[RawImuBlock] | Source) -> Source:
    """Normalise any accepted sample source to ``source(t_from, t_to) -> RawImuBlock``."""
    if callable(src) and not isinstance(src, RawImuBlock):
        return src
    blocks: Iterator[RawImuBlock] = iter([src] if isinstance(src, RawImuBlock) else src)
    pending: list[RawImuBlock] = []

    def take(t_from: int, t_to: int) -> RawImuBlock:
        parts = []
        while True:
            if not pending:
                nxt = next(blocks, None)
                if nxt is None:
                    break
                pending.append(nxt)
            blk = pending[0]
            t = blk.t_true_ns
            sel = (t >= t_from) & (t < t_to)
            if sel.any():
                parts.append(_slice(blk, sel))
            if len(t) and t[-1] >= t_to:
                break
            pending.pop(0)
        if not parts:
            return _slice(_EMPTY, np.zeros(0, bool))
        return RawImuBlock(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))

    return take


_FIELDS = ("t_true_ns", "acc", "gyro", "mag", "temp_c", "flags")
_EMPTY = RawImuBlock(np.zeros(0, np.int64), np.zeros((0, 3), np.int16), np.zeros((0, 3), np.int16),
                     np.zeros((0, 3), np.int16), np.zeros(0), np.zeros(0, np.uint8))


def _slice(b: RawImuBlock, sel: NDArray[np.bool_]) -> RawImuBlock:
    return RawImuBlock(*(getattr(b, f)[sel] for f in _FIELDS))


class VirtualNode:
    """One node on its own pty and thread. ``start()``, ``stop()``; a context manager.

    ``port`` is the path the host opens (stable across unplugs), ``uri`` the driver URI.
    Raises ValueError for bad parameters. Thread-safe fault calls: :meth:`reboot`,
    :meth:`unplug`, :meth:`set_faults`.
    """

    def __init__(self, params: VirtualNodeParams,
                 source: RawImuBlock | Iterable[RawImuBlock] | Source | None = None,
                 scales: ImuScales | None = None, link_dir: Path | None = None) -> None:
        if not 1 <= params.samples_per_frame <= 16:
            raise ValueError(f"samples_per_frame must be 1..16, got {params.samples_per_frame}")
        if not 0 <= params.node_id <= 255:
            raise ValueError(f"node_id must be 0..255, got {params.node_id}")
        self.params = params
        if source is None:
            synth = SyntheticMotion(seed=params.seed)
            source, scales = synth, scales or synth.scales
        self._source = _as_source(source)
        self.scales = scales or icm20948_scales()
        self._base_scales = self.scales
        self._rng = np.random.default_rng(params.seed + 7919)
        self._faults = params.faults
        self.counters = NodeCounters()
        #: each SAMPLE frame written: (host time its last sample was measured, host time of the
        #: write), ns, the newest 8192 (ground truth for tests of the host's wake-up timing: a
        #: frame written late is the node's lateness, not the driver's)
        self.sample_writes: deque[tuple[int, int]] = deque(maxlen=8192)
        self._sample_last_ht: deque[int] = deque()  # queued SAMPLE frames' last sample times
        self._own_dir = link_dir is None
        self._dir = link_dir if link_dir is not None else Path(
            tempfile.mkdtemp(prefix="kinefuse-node-"))
        self.port = self._dir / params.name
        self.uri = f"imu+serial://{self.port}?name={params.name}"
        # state (touched only by the node thread once started)
        self._master = -1
        self._slave = -1
        self._seq = 0
        self._boot = params.boot_count
        self._streaming = False
        self._spf = params.samples_per_frame
        self._acc_fs = int(self.scales.acc_fs_g)
        self._gyro_fs = int(self.scales.gyro_fs_dps)
        self._decoder = Decoder()
        self._pending: list[tuple[int, int, Message]] = []  # (due_ns, tiebreak, message)
        self._tiebreak = itertools.count()
        self._buf: list[tuple[int, tuple[int, ...]]] = []  # (host_true_ns, record)
        self._ahead: deque[tuple[int, tuple[int, ...]]] = deque()  # pulled, not yet measured
        self._cursor_true_ns = 0
        self._t0_host_ns = 0
        self._t0_true_ns = 0
        self._clocks: dict[int, NodeClock] = {}
        self._boot_host_ns = 0
        self._unplugged_until = 0
        # requests from other threads
        self._lock = threading.Lock()
        self._req_reboot = False
        self._req_unplug_s: float | None = None
        self._req_errors: list[tuple[int, str]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    # -- public control -----------------------------------------------------------------------
    def start(self) -> VirtualNode:
        now = time.monotonic_ns()
        self._t0_host_ns = now
        self._boot_host_ns = now
        self._clocks[self._boot] = NodeClock(self.params.clock, now, self._rng)
        self._plug()
        self._thread = threading.Thread(target=self._run, name=f"vnode-{self.params.name}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._unplug_now()
        if self._own_dir:
            try:
                self._dir.rmdir()
            except OSError:
                pass

    def __enter__(self) -> VirtualNode:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def reboot(self) -> None:
        """Reset the node now (seq 0, clock restarts, configuration lost, INFO at boot)."""
        with self._lock:
            self._req_reboot = True

    def unplug(self, duration_s: float) -> None:
        """Remove the pty now; a new one appears behind the same path after ``duration_s``."""
        with self._lock:
            self._req_unplug_s = duration_s

    def report_error(self, code: int, text: str) -> None:
        """Make the node send an ERROR message now (e.g. 3 = magnetometer not found)."""
        with self._lock:
            self._req_errors.append((code, text[:32]))

    def set_faults(self, faults: NodeFaults) -> None:
        with self._lock:
            self._faults = faults

    @property
    def boot_count(self) -> int:
        return self._boot

    @property
    def streaming(self) -> bool:
        return self._streaming

    def true_host_ns(self, t_device_us: int, boot: int | None = None) -> int:
        """Ground truth: the host time at which the node clock (of ``boot``) read ``t_device_us``
        (raw u32; unwrapped to the reading nearest the node clock's current value)."""
        clock = self._clocks[self._boot if boot is None else boot]
        now = clock.node_us_unwrapped(time.monotonic_ns(), jitter=False)
        near = now + ((t_device_us - now + (1 << 31)) % (1 << 32)) - (1 << 31)
        return clock.host_ns(near)

    # -- pty ------------------------------------------------------------------------------------
    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: the link is 8-bit clean
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.port.with_name(self.port.name + ".new")
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.port)
        self._decoder.reset()

    def _unplug_now(self) -> None:
        try:
            self.port.unlink()
        except FileNotFoundError:
            pass
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1
        self._pending.clear()
        self._sample_last_ht.clear()

    # -- the node's firmware ---------------------------------------------------------------------
    def _clock(self) -> NodeClock:
        return self._clocks[self._boot]

    def _send(self, msg_type: str, due_ns: int = 0, items: list[tuple[int, ...]] | None = None,
              **fields: Any) -> None:
        msg = make(msg_type, node=self.params.node_id, seq=0, items=items or (), **fields)
        heapq.heappush(self._pending, (due_ns, next(self._tiebreak), msg))

    def _info_fields(self) -> dict[str, Any]:
        s = self.scales
        fw = self.params.firmware
        boot = self._boot if self.params.persistent_boot_count else self.params.boot_count
        return dict(serial=self.params.serial, fw_major=fw[0], fw_minor=fw[1], fw_patch=fw[2],
                    boot_count=boot & 0xFFFF, chip=s.chip[:16], acc_fs_g=s.acc_fs_g,
                    gyro_fs_dps=s.gyro_fs_dps, acc_scale=s.acc_mps2_per_lsb,
                    gyro_scale=s.gyro_rps_per_lsb, mag_scale=s.mag_ut_per_lsb,
                    temp_scale=1.0 / TEMP_LSB_PER_C, temp_offset=TEMP_OFFSET_C,
                    odr_hz=s.odr_hz, samples_per_frame=self._spf,
                    streaming=int(self._streaming))

    def _handle(self, msg: Message, now: int) -> None:
        t = msg.type
        if t == MsgType.HELLO:
            self._send("INFO", **self._info_fields())
        elif t == MsgType.SYNC_REQ:
            f = self._faults
            up = self._rng.exponential(f.sync_jitter_us) * 1000 if f.sync_jitter_us else 0.0
            down = self._rng.exponential(f.sync_jitter_us) * 1000 if f.sync_jitter_us else 0.0
            recv = now + int(up)
            sent = recv + int(self._rng.uniform(20_000, 80_000))
            clock = self._clock()
            # node_t3_us is stamped when the frame is written (like firmware stamping just before
            # the UART TX), minus the emulated downlink delay: see _write_due
            self._send("SYNC_RESP", due_ns=sent + int(down), host_t1_ns=msg.fields["host_t1_ns"],
                       node_t2_us=clock.node_u32(recv), node_t3_us=int(down))
        elif t == MsgType.CONFIG:
            self._configure(msg)
        else:
            self._send("NACK", ack_seq=msg.seq, ack_type=int(t), reason=1,
                       detail=f"{t.name} is not for nodes"[:24])

    def _configure(self, msg: Message) -> None:
        f = msg.fields
        odr, acc, gyro, spf = (int(f["odr_hz"]), int(f["acc_fs_g"]), int(f["gyro_fs_dps"]),
                               int(f["samples_per_frame"]))
        bad = None
        if odr and abs(odr - self.scales.odr_hz) > 0.5:
            bad = "odr_hz"  # a given sample stream cannot be resampled
        elif acc and acc not in ACC_LSB_PER_G:
            bad = "acc_fs_g"
        elif gyro and gyro not in GYRO_LSB_PER_DPS:
            bad = "gyro_fs_dps"
        elif not 1 <= spf <= 16:
            bad = "samples_per_frame"
        if bad is not None:
            self._send("NACK", ack_seq=msg.seq, ack_type=int(MsgType.CONFIG), reason=2, detail=bad)
            return
        self._acc_fs = acc or self._acc_fs
        self._gyro_fs = gyro or self._gyro_fs
        self._spf = spf
        base = self._base_scales
        self.scales = ImuScales(
            chip=base.chip, acc_fs_g=float(self._acc_fs), gyro_fs_dps=float(self._gyro_fs),
            acc_mps2_per_lsb=base.acc_mps2_per_lsb * self._acc_fs / base.acc_fs_g,
            gyro_rps_per_lsb=base.gyro_rps_per_lsb * self._gyro_fs / base.gyro_fs_dps,
            mag_ut_per_lsb=base.mag_ut_per_lsb, odr_hz=base.odr_hz)
        if f["streaming"] and not self._streaming:
            self._buf.clear()
        if (acc or gyro) and self._ahead:
            # samples pulled ahead were scaled with the old ranges: pull them again
            self._cursor_true_ns = self._ahead[0][0] - self._t0_host_ns + self._t0_true_ns
            self._ahead.clear()
        self._streaming = bool(f["streaming"])
        self._send("ACK", ack_seq=msg.seq, ack_type=int(MsgType.CONFIG))
        self._send("INFO", **self._info_fields())

    def _rescale(self, counts: NDArray[np.int16], base_fs: float, fs: float) -> NDArray[np.int64]:
        c = counts.astype(np.int64)
        if fs == base_fs:
            return c
        return np.clip(np.round(c * (base_fs / fs)), -32768, 32767).astype(np.int64)

    def _fill(self, now: int) -> None:
        """Pull the source ahead of real time (in 100 ms slices, so the chip model is not run on
        every loop) into ``_ahead`` as (host_true_ns, record) pairs, records in wire order."""
        horizon = now - self._t0_host_ns + self._t0_true_ns + 50_000_000
        while self._cursor_true_ns <= horizon:
            t_from = self._cursor_true_ns
            t_to = t_from + 100_000_000
            blk = self._source(t_from, t_to)
            self._cursor_true_ns = t_to
            n = len(blk.t_true_ns)
            if n == 0:
                continue
            host_true = (blk.t_true_ns - self._t0_true_ns + self._t0_host_ns).tolist()
            base = self._base_scales
            acc = self._rescale(blk.acc, base.acc_fs_g, self._acc_fs).tolist()
            gyro = self._rescale(blk.gyro, base.gyro_fs_dps, self._gyro_fs).tolist()
            mag = blk.mag.astype(np.int64).tolist()
            temp = np.round((blk.temp_c - TEMP_OFFSET_C) * TEMP_LSB_PER_C).astype(np.int64).tolist()
            flags = blk.flags.astype(np.int64).tolist()
            for i in range(n):
                self._ahead.append((host_true[i], (*acc[i], *gyro[i], *mag[i], temp[i], flags[i])))

    def _produce(self, now: int) -> None:
        """Move the samples measured by ``now`` into SAMPLE frames (when streaming)."""
        ahead = self._ahead
        clock = self._clock()
        while ahead and ahead[0][0] <= now:
            ht, rec = ahead.popleft()
            if not self._streaming:
                continue
            if self._master < 0:
                self.counters.samples_lost_unplugged += 1
                continue
            self._buf.append((ht, (clock.node_u32(ht), *rec)))
            if len(self._buf) >= self._spf:
                self._sample_last_ht.append(self._buf[-1][0])
                self._send("SAMPLE", items=[r for _, r in self._buf])
                self._buf = []

    def _next_due(self, now: int) -> int:
        """When the loop must wake up next (ns)."""
        due = now + 20_000_000
        if self._pending:
            due = min(due, self._pending[0][0])
        if self._streaming and self._ahead:
            k = self._spf - len(self._buf) - 1
            if k < len(self._ahead):
                due = min(due, self._ahead[k][0])
        return due

    def _write_due(self, now: int) -> None:
        faults = self._faults
        while self._pending and self._pending[0][0] <= now:
            _, _, msg = heapq.heappop(self._pending)
            n_samples = len(msg.items)
            last_ht = self._sample_last_ht.popleft() if msg.type == MsgType.SAMPLE else 0
            fields = msg.fields
            if msg.type == MsgType.SYNC_RESP:
                fields = dict(fields)
                fields["node_t3_us"] = self._clock().node_u32(
                    time.monotonic_ns() - int(fields["node_t3_us"]))
            # the sequence number is the transmit order (every frame the node sends counts)
            msg = Message(msg.type, msg.node, self._seq, fields, msg.items)
            self._seq = (self._seq + 1) & 0xFFFF
            frame = encode(msg, version=self.params.protocol_version)
            if faults.loss_prob and self._rng.random() < faults.loss_prob:
                self.counters.frames_lost_injected += 1
                self.counters.samples_lost_injected += n_samples
                continue
            if faults.corrupt_prob and self._rng.random() < faults.corrupt_prob:
                b = bytearray(frame)
                k = int(self._rng.integers(1, len(b) - 1))
                b[k] ^= 1 << int(self._rng.integers(8))
                frame = bytes(b)
                self.counters.frames_corrupted += 1
            try:
                os.write(self._master, frame)
            except BlockingIOError:
                # TX queue full: the frame had its sequence number, so the host sees the gap
                self.counters.frames_lost_tx_full += 1
                self.counters.samples_lost_tx_full += n_samples
                continue
            except OSError as exc:
                if exc.errno in (errno.EIO, errno.EBADF):
                    return
                raise
            self.counters.frames_sent += 1
            self.counters.samples_sent += n_samples
            if msg.type == MsgType.SAMPLE:
                self.sample_writes.append((last_ht, time.monotonic_ns()))

    def _do_reboot(self, now: int) -> None:
        self.counters.reboots += 1
        self._boot += 1
        self._seq = 0
        self._streaming = False
        self._spf = self.params.samples_per_frame
        self.scales = self._base_scales
        self._acc_fs = int(self.scales.acc_fs_g)
        self._gyro_fs = int(self.scales.gyro_fs_dps)
        self._buf.clear()
        self._pending.clear()
        self._sample_last_ht.clear()
        self._decoder.reset()
        # the clock restarts near 0 at boot; keep the crystal's skew
        cp = self.params.clock
        self._clocks[self._boot] = NodeClock(
            NodeClockParams(int(self._rng.integers(0, 2000)), cp.skew_ppm, cp.jitter_us), now,
            self._rng)
        self._boot_host_ns = now
        self._send("INFO", due_ns=now + 50_000_000, **self._info_fields())

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # surfaced to tests through .error
            self.error = exc

    def _loop(self) -> None:
        next_status = time.monotonic_ns() + int(self.params.status_period_s * 1e9)
        while not self._stop.is_set():
            now = time.monotonic_ns()
            with self._lock:
                reboot, self._req_reboot = self._req_reboot, False
                unplug_s, self._req_unplug_s = self._req_unplug_s, None
                errors, self._req_errors = self._req_errors, []
            for code, text in errors:
                self._send("ERROR", code=code, text=text)
            if reboot:
                self._do_reboot(now)
            if unplug_s is not None:
                self.counters.unplugs += 1
                self._unplug_now()
                self._unplugged_until = now + int(unplug_s * 1e9)
            if self._master < 0 and now >= self._unplugged_until:
                self._plug()
            self._fill(now)
            self._produce(now)
            if now >= next_status:
                next_status += int(self.params.status_period_s * 1e9)
                if self._master >= 0:
                    c = self.counters
                    self._send("STATUS", uptime_ms=((now - self._boot_host_ns) // 1_000_000)
                               & 0xFFFFFFFF, dropped_samples=c.samples_lost_tx_full & 0xFFFFFFFF,
                               crc_errors=c.host_errors, rx_frames=c.host_frames,
                               battery_mv=self.params.battery_mv, battery_pct=80)
            if self._master >= 0:
                self._write_due(now)
            timeout_s = max(0.0, min(self._next_due(now), next_status) - now) / 1e9
            if self._master < 0:
                time.sleep(min(timeout_s, 0.01))
                continue
            try:
                ready, _, _ = select.select([self._master], [], [], timeout_s)
            except (OSError, ValueError):
                continue
            if not ready:
                continue
            now = time.monotonic_ns()  # receive time of what is waiting (node_t2 of a SYNC)
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError:
                # EIO: no process has the slave open (host closed the port); keep running
                time.sleep(0.005)
                continue
            errs_before = sum(self._decoder.errors.values())
            for msg in self._decoder.feed(data):
                if msg.node not in (self.params.node_id, 0xFF):
                    continue
                self.counters.host_frames += 1
                self._handle(msg, now)
            self.counters.host_errors += sum(self._decoder.errors.values()) - errs_before
            self._write_due(time.monotonic_ns())
