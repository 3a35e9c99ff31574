"""``cam+sim://SCENARIO``: the simulated rig's ceiling CCTV camera as a camera backend.

Each ``read`` renders the next frame (lazily; see drivers/sim/render.py). ``t_sample_ns`` is the
epoch plus the frame's stamped capture time (true middle of exposure plus the scenario's
``camera.latency_ms``, so a configured latency shows up as a camera-to-IMU offset),
``t_recv_ns`` adds 5 ms of transfer. In real time (the default) a frame is returned once its
receive time has passed (None if that is beyond ``timeout``); with ``realtime=0`` at once.
``last_truth`` holds the :class:`drivers.sim.rig.FrameTruth` of the frame just returned.
See drivers/sim/uri.py for the query keys.
"""

from __future__ import annotations

import time

from drivers.base import CameraDriver
from drivers.sim import uri as simuri
from drivers.sim.rig import FrameTruth
from edge.types import DriverEvent, EventKind, Frame

TRANSFER_NS = 5_000_000


class SimCamera(CameraDriver):
    schemes = ("cam+sim",)

    def __init__(self, uri: str) -> None:
        super().__init__(uri)
        self._su = simuri.parse(uri)
        self._i = 0
        self._lap = 0
        self.exhausted = False
        self.last_truth: FrameTruth | None = None

    @property
    def info(self) -> str:
        return (f"simulated ceiling CCTV from {self._su.path.name} "
                f"({'real time' if self._su.realtime else 'as fast as read'})")

    def _open(self) -> None:
        self.rig, self.epoch_ns = simuri.shared_rig(self._su)
        self._emit(DriverEvent(self.uri, EventKind.CONNECTED, time.monotonic_ns(), self.info))

    def _read(self, timeout: float) -> Frame | None:
        rig = self.rig
        if self._i >= rig.n_frames:
            if not self._su.loop:
                if not self.exhausted:
                    self.exhausted = True
                    self._emit(DriverEvent(self.uri, EventKind.INFO, time.monotonic_ns(),
                                           "end of scenario"))
                time.sleep(max(0.0, min(timeout, 0.05)))
                return None
            self._lap += 1
            self._i = 0
        lap_ns = int(round(rig.duration_s * 1e9)) + 10_000_000
        base = self.epoch_ns + self._lap * lap_ns
        tr = rig.frame_truth(self._i)
        t_sample = base + tr.t_stamp_ns
        t_recv = t_sample + TRANSFER_NS
        if self._su.realtime:
            now = time.monotonic_ns()
            if t_recv > now + int(timeout * 1e9):
                time.sleep(max(0.0, timeout))
                return None
            if t_recv > now:
                time.sleep((t_recv - now) * 1e-9)
        frame, tr = rig.frame(self._i)
        self._i += 1
        self.last_truth = tr
        return Frame(camera="sim", seq=frame.seq + self._lap * rig.n_frames, t_sample_ns=t_sample,
                     t_recv_ns=t_recv if self._su.realtime else t_sample + TRANSFER_NS,
                     t_device_ns=tr.t_stamp_ns, image=frame.image, field="frame")

    def _close(self) -> None:
        simuri.release(self._su)
