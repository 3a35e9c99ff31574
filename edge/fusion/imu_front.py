"""The IMU side of the loop: five per-IMU orientation filters -> segment orientations at any time.

A thin adapter over issue 4's filters and :class:`edge.skeleton.Mounting` (sensor-to-segment
calibration), used the same way live (:class:`ImuFront`, one sample at a time) and offline
(:func:`offline_orientations`, whole blocks). Orientations are interpolated (slerp) to a camera
frame's capture time.

Two IMU stages: ``body=True`` runs :class:`edge.orientation.body.BodyOrientation` (the five
filters plus the elbow as a 2-DOF joint: the upper arm's and forearm's orientations constrain
each other after every sample); ``body=False`` five independent
:class:`edge.orientation.OrientationFilter` (the previous stage, kept for comparison).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from edge import quat
from edge.skeleton import Mounting
from edge.types import SEGMENTS, ImuSample, ImuScales, RawImuBlock, SampleFlags

F64 = NDArray[np.float64]


MagCalibration = Mapping[str, tuple[F64, F64]]
"""Per segment (hard-iron offset uT (3,), soft-iron correction matrix (3, 3)), as
:func:`edge.orientation.calibration.fit_mag_calibration` finds them at installation."""


def _body(mounting: Mounting, params: object | None, batched: bool = False,
          mag_calibration: MagCalibration | None = None) -> object:
    """A BodyOrientation whose segment orientations follow ``mounting``'s convention.

    ``batched``: the caller feeds all five nodes' samples of one period in one update, so each
    elbow constraint runs once per period instead of twice (once per upper-arm and once per
    forearm sample); its time constant is halved to remove violations at the same rate."""
    from dataclasses import replace

    from edge.orientation.body import ARM_JOINTS, BodyOrientation

    joints = tuple(replace(j, tau_s=0.5 * j.tau_s) for j in ARM_JOINTS) if batched else ARM_JOINTS
    body = BodyOrientation(params, joints=joints,  # type: ignore[arg-type]
                           mag_calibration=mag_calibration)
    # Mounting: q_sensor = q_segment * q_mount; BodyOrientation: q_segment = q_filter * m
    for i, s in enumerate(SEGMENTS):
        body.mounting[s] = quat.conj(np.asarray(mounting.q_mount[i], dtype=np.float64))
    return body


class ImuFront:
    """Live: ``push(sample)`` per IMU sample (any node order), ``orientations_at(t_ns)`` per frame.

    Keeps each node's last two (time, sensor quaternion) pairs and slerps between them (or holds
    the newest one when the frame is later than every sample). ``body``: the elbow-constrained
    :class:`BodyOrientation` (True) or five independent filters (False).
    """

    def __init__(self, mounting: Mounting | None = None, params: object | None = None,
                 body: bool = False) -> None:
        from edge.orientation import OrientationFilter

        self.mounting = mounting or Mounting.identity()
        self._body = _body(self.mounting, params, batched=True) if body else None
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
        if self._body is not None:
            # each elbow constraint once per sample period, on its forearm's sample (the joints
            # were built with the halved time constant for that); the filter step and the
            # sample flags are BodyOrientation's own
            self._body.constrain = sample.node.endswith("_forearm")  # type: ignore[attr-defined]
            q_seg = self._body.update_imu(sample.node, sample)  # type: ignore[attr-defined]
            # kept as the sensor orientation, so both stages share the interpolation below
            q = quat.mul(q_seg, self.mounting.q_mount[SEGMENTS.index(sample.node)])
        else:
            q = self._filters[sample.node].update(sample.gyro_rps, sample.acc_mps2,
                                                  sample.mag_ut, min(dt, 0.1))
        hist.append((sample.t_sample_ns, q))
        if len(hist) > 2:
            del hist[0]

    def ready(self) -> bool:
        return all(self._last[s] for s in SEGMENTS)

    def gyro_bias(self, node: str) -> F64 | None:
        """The node filter's current gyro bias estimate (rad/s, sensor frame), or None when
        this stage offers none (BodyOrientation) or the node is unknown."""
        f = self._filters.get(node) if self._body is None else None
        return None if f is None else np.asarray(f.bias, dtype=np.float64)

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
                         params: object | None = None, body: bool = False,
                         mag_calibration: MagCalibration | None = None) -> tuple[F64, F64]:
    """Run the IMU stage over whole raw blocks; return (segment, sensor) orientations
    (F, 5, 4) at the frame times (same clock as the blocks' ``t_true_ns``).

    ``body``: :class:`BodyOrientation` (elbow constraint), the five nodes' samples merged in time
    order as they would arrive live; else five independent filters. ``mag_calibration``: each
    node's magnetometer calibration (else the raw field)."""
    from edge.orientation import OrientationFilter

    cal = dict(mag_calibration or {})
    if body:
        return _offline_body(blocks, scales, t_frames_ns, mounting or Mounting.identity(), params,
                             cal or None)
    sens = []
    for s in SEGMENTS:
        b = blocks[s]
        gyr = b.gyro.astype(np.float64) * scales.gyro_rps_per_lsb
        acc = b.acc.astype(np.float64) * scales.acc_mps2_per_lsb
        mag = b.mag.astype(np.float64) * scales.mag_ut_per_lsb
        t = np.asarray(b.t_true_ns, dtype=np.int64)
        rate = 1e9 / float(np.median(np.diff(t)))
        q = OrientationFilter(params, *cal.get(s, (None, None))).run(  # type: ignore[arg-type]
            gyr, acc, mag, rate)
        sens.append(_interp(t, q, np.asarray(t_frames_ns, dtype=np.int64)))
    sensor = np.stack(sens, axis=1)
    m = mounting or Mounting.identity()
    return m.segment_orientations(sensor), sensor


def _offline_body(blocks: Mapping[str, RawImuBlock], scales: ImuScales,
                  t_frames_ns: NDArray[np.int64], mounting: Mounting,
                  params: object | None,
                  mag_calibration: MagCalibration | None = None) -> tuple[F64, F64]:
    """BodyOrientation over whole blocks: the k-th samples of the five nodes (the same nominal
    rate) go in as one update, so the elbow constraints run once per sample period, not once per
    node sample (five times cheaper, the same constraint rate per joint)."""
    body = _body(mounting, params, batched=True, mag_calibration=mag_calibration)
    data = []
    for s in SEGMENTS:
        b = blocks[s]
        gyr = b.gyro.astype(np.float64) * scales.gyro_rps_per_lsb
        acc = b.acc.astype(np.float64) * scales.acc_mps2_per_lsb
        fl = np.asarray(b.flags).astype(np.int64)
        # the sample flags as BodyOrientation.update_imu reads them live: a clipped axis is not
        # trusted, a stale or overflowed magnetometer reading is skipped
        gyr[(fl & int(SampleFlags.GYRO_CLIPPED)) != 0] = np.nan
        acc[(fl & int(SampleFlags.ACC_CLIPPED)) != 0] = np.nan
        mag_ok = (fl & int(SampleFlags.MAG_OVERFLOW | SampleFlags.MAG_STALE)) == 0
        mag = [m if ok else None for m, ok in zip(
            (b.mag.astype(np.float64) * scales.mag_ut_per_lsb).tolist(), mag_ok.tolist(),
            strict=True)]
        data.append((gyr.tolist(), acc.tolist(), mag))
    times = [np.asarray(blocks[s].t_true_ns, dtype=np.int64) for s in SEGMENTS]
    n = max(t.size for t in times)
    out = [np.empty((t.size, 4)) for t in times]
    t_ref = max(times, key=lambda t: t.size)
    nominal = float(np.median(np.diff(t_ref))) * 1e-9 if t_ref.size > 1 else 1.0 / 225.0
    for k in range(n):
        batch = {s: (data[i][0][k], data[i][1][k], data[i][2][k])
                 for i, s in enumerate(SEGMENTS) if k < times[i].size}
        dt = nominal if k == 0 else min(max((int(t_ref[k]) - int(t_ref[k - 1])) * 1e-9, 1e-5),
                                        0.1)
        q = body.update(batch, dt)  # type: ignore[attr-defined]
        for i in range(len(SEGMENTS)):
            if k < times[i].size:
                out[i][k] = q[i]
    seg = np.stack([_interp(times[i], out[i], np.asarray(t_frames_ns, dtype=np.int64))
                    for i in range(len(SEGMENTS))], axis=1)
    return seg, quat.mul(seg, mounting.q_mount)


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
