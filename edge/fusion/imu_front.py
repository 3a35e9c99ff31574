"""The IMU side of the loop: five per-IMU orientation filters -> segment orientations at any time.

A thin adapter over :class:`edge.orientation.OrientationFilter` (issue 4's filter) and
:class:`edge.skeleton.Mounting` (sensor-to-segment calibration), used the same way live
(:class:`ImuFront`, one sample at a time) and offline (:func:`offline_orientations`, whole
blocks). Orientations are interpolated (slerp) to a camera frame's capture time.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from edge import quat
from edge.skeleton import Mounting
from edge.types import SEGMENTS, ImuSample, ImuScales, RawImuBlock

F64 = NDArray[np.float64]


class ImuFront:
    """Live: ``push(sample)`` per IMU sample (any node order), ``orientations_at(t_ns)`` per frame.

    Keeps each node's last two (time, sensor quaternion) pairs and slerps between them (or holds
    the newest one when the frame is later than every sample).
    """

    def __init__(self, mounting: Mounting | None = None, params: object | None = None) -> None:
        from edge.orientation import OrientationFilter

        self.mounting = mounting or Mounting.identity()
        self._filters = {s: OrientationFilter(params) for s in SEGMENTS}  # type: ignore[arg-type]
        self._last: dict[str, list[tuple[int, F64]]] = {s: [] for s in SEGMENTS}

    def push(self, sample: ImuSample) -> None:
        """Feed one sample; samples of unknown nodes are ignored (other sensors on the bus)."""
        if sample.node not in self._filters:
            return
        hist = self._last[sample.node]
        dt = (sample.t_sample_ns - hist[-1][0]) * 1e-9 if hist else 1.0 / 225.0
        if dt <= 0:
            return  # a duplicate or reordered sample: the filter only runs forward
        q = self._filters[sample.node].update(sample.gyro_rps, sample.acc_mps2, sample.mag_ut,
                                              min(dt, 0.1))
        hist.append((sample.t_sample_ns, q))
        if len(hist) > 2:
            del hist[0]

    def ready(self) -> bool:
        return all(self._last[s] for s in SEGMENTS)

    def sensor_orientations_at(self, t_ns: int) -> F64:
        out = np.empty((len(SEGMENTS), 4))
        for i, s in enumerate(SEGMENTS):
            h = self._last[s]
            if not h:
                out[i] = quat.IDENTITY
            elif len(h) == 1 or t_ns >= h[-1][0]:
                out[i] = h[-1][1]
            else:
                (t0, q0), (t1, q1) = h
                a = float(np.clip((t_ns - t0) / max(t1 - t0, 1), 0.0, 1.0))
                out[i] = quat.slerp(q0, q1, a)
        return out

    def orientations_at(self, t_ns: int) -> F64:
        """Segment orientations (5, 4) at ``t_ns`` (sensor-to-segment calibration applied)."""
        return self.mounting.segment_orientations(self.sensor_orientations_at(t_ns))


def _interp(t_src: NDArray[np.int64], q: F64, t_dst: NDArray[np.int64]) -> F64:
    idx = np.clip(np.searchsorted(t_src, t_dst) - 1, 0, len(t_src) - 2)
    t0 = t_src[idx]
    t1 = t_src[idx + 1]
    a = np.clip((t_dst - t0) / np.maximum(t1 - t0, 1), 0.0, 1.0)
    return np.asarray(quat.slerp(q[idx], q[idx + 1], a))


def offline_orientations(blocks: Mapping[str, RawImuBlock], scales: ImuScales,
                         t_frames_ns: NDArray[np.int64], mounting: Mounting | None = None,
                         params: object | None = None) -> tuple[F64, F64]:
    """Run the five filters over whole raw blocks; return (segment, sensor) orientations
    (F, 5, 4) at the frame times (same clock as the blocks' ``t_true_ns``)."""
    from edge.orientation import OrientationFilter

    sens = []
    for s in SEGMENTS:
        b = blocks[s]
        gyr = b.gyro.astype(np.float64) * scales.gyro_rps_per_lsb
        acc = b.acc.astype(np.float64) * scales.acc_mps2_per_lsb
        mag = b.mag.astype(np.float64) * scales.mag_ut_per_lsb
        t = np.asarray(b.t_true_ns, dtype=np.int64)
        rate = 1e9 / float(np.median(np.diff(t)))
        q = OrientationFilter(params).run(gyr, acc, mag, rate)  # type: ignore[arg-type]
        sens.append(_interp(t, q, np.asarray(t_frames_ns, dtype=np.int64)))
    sensor = np.stack(sens, axis=1)
    m = mounting or Mounting.identity()
    return m.segment_orientations(sensor), sensor


def orientations_from_samples(samples: list[ImuSample], t_frames_ns: NDArray[np.int64],
                              mounting: Mounting | None = None,
                              params: object | None = None) -> F64:
    """Segment orientations (F, 5, 4) at frame times from received samples (any node order):
    each node's samples sorted by ``t_sample_ns`` and filtered at their median rate (the same
    filter as :func:`offline_orientations`, on what actually came over the link)."""
    from edge.orientation import OrientationFilter

    sens = []
    for s in SEGMENTS:
        got = sorted((x for x in samples if x.node == s), key=lambda x: x.t_sample_ns)
        if len(got) < 2:
            raise ValueError(f"no samples from node {s!r}")
        t = np.array([x.t_sample_ns for x in got], dtype=np.int64)
        gyr = np.array([x.gyro_rps for x in got])
        acc = np.array([x.acc_mps2 for x in got])
        mag = np.array([x.mag_ut for x in got])
        rate = 1e9 / float(np.median(np.diff(t)))
        q = OrientationFilter(params).run(gyr, acc, mag, rate)  # type: ignore[arg-type]
        sens.append(_interp(t, q, np.asarray(t_frames_ns, dtype=np.int64)))
    m = mounting or Mounting.identity()
    return m.segment_orientations(np.stack(sens, axis=1))
