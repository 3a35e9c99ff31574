"""``imu+sim://SCENARIO[#segment]``: the simulated rig's IMU nodes as an IMU backend.

Yields :class:`edge.types.ImuSample` computed by :class:`drivers.sim.rig.Rig` (raw int16 counts
and SI values from the announced scales). Without a fragment all five nodes are served, in time
order. ``t_sample_ns`` is the epoch plus the sample's true time (a perfectly synchronised clock:
the serial path through drivers/sim/virtual_node.py is the way to exercise clock sync),
``t_recv_ns`` adds a 2 ms transport delay, ``t_device_us`` is the node's own drifting u32 clock.
In real time (the default) ``read`` returns the samples whose receive time has passed; with
``realtime=0`` it returns the next batch at once. See drivers/sim/uri.py for the query keys.

Not simulated here: frame loss, reboots, unplugging (the virtual serial node does those).
"""

from __future__ import annotations

import heapq
import time

from drivers.base import ImuDriver
from drivers.errors import DriverError
from drivers.sim import uri as simuri
from edge.types import SEGMENTS, DriverEvent, EventKind, ImuSample

BATCH = 64


class SimImuDriver(ImuDriver):
    schemes = ("imu+sim",)

    def __init__(self, uri: str) -> None:
        super().__init__(uri)
        self._su = simuri.parse(uri)
        seg = self._su.fragment
        if seg and seg not in SEGMENTS:
            raise DriverError(f"{uri!r}: unknown segment {seg!r}; accepted: {', '.join(SEGMENTS)}")
        self.segments = (seg,) if seg else SEGMENTS
        self._queue: list[ImuSample] = []
        self._pos = 0
        self._lap = 0
        self.exhausted = False

    @property
    def info(self) -> str:
        return (f"simulated ICM-20948 node(s) {', '.join(self.segments)} from "
                f"{self._su.path.name} ({'real time' if self._su.realtime else 'as fast as read'})")

    def _open(self) -> None:
        self.rig, self.epoch_ns = simuri.shared_rig(self._su)
        self._load_lap()
        self._emit(DriverEvent(self.uri, EventKind.CONNECTED, time.monotonic_ns(), self.info))

    def _load_lap(self) -> None:
        rig = self.rig
        lap_ns = int(round(rig.duration_s * 1e9)) + 10_000_000
        epoch = self.epoch_ns + self._lap * lap_ns
        per = [rig.imu_samples(s, epoch_ns=epoch) for s in self.segments]
        self._queue = list(heapq.merge(*per, key=lambda s: s.t_sample_ns))
        self._pos = 0

    def _read(self, timeout: float) -> list[ImuSample]:
        if self._pos >= len(self._queue):
            if self._su.loop:
                self._lap += 1
                self._load_lap()
            else:
                if not self.exhausted:
                    self.exhausted = True
                    self._emit(DriverEvent(self.uri, EventKind.INFO, time.monotonic_ns(),
                                           "end of scenario"))
                time.sleep(max(0.0, min(timeout, 0.05)))
                return []
        if not self._su.realtime:
            out = self._queue[self._pos:self._pos + BATCH]
            self._pos += len(out)
            return out
        deadline = time.monotonic_ns() + int(timeout * 1e9)
        nxt = self._queue[self._pos].t_recv_ns
        if nxt > time.monotonic_ns():
            time.sleep(max(0.0, (min(nxt, deadline) - time.monotonic_ns()) * 1e-9))
        now = time.monotonic_ns()
        j = self._pos
        while j < len(self._queue) and self._queue[j].t_recv_ns <= now:
            j += 1
        out = self._queue[self._pos:j]
        self._pos = j
        return out

    def _close(self) -> None:
        self._queue = []
        simuri.release(self._su)
