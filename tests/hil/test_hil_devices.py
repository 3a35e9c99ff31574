"""On real hardware: rate, jitter, timestamp order, at-rest accelerometer norm (see conftest.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.registry import open_camera, open_imu
from edge.topics import CAMERA_RATE_HZ, IMU_RATE_HZ
from edge.types import GRAVITY_MPS2, EventKind, Frame, ImuSample, SampleFlags

pytestmark = pytest.mark.hil


def _record_imu(uri: str, seconds: float) -> tuple[list[ImuSample], float, list]:
    drv = open_imu(uri)
    with drv:
        drv.read(0.1)  # drop what piled up during set-up
        drv.poll_events()
        out: list[ImuSample] = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            out += drv.read(0.2)
        scales = getattr(drv, "scales", None)
        expected = float(getattr(scales, "odr_hz", 0.0) or IMU_RATE_HZ)
        return out, expected, drv.poll_events()


def test_imu_rate_jitter_order_and_rest(imu_uri: str, seconds: float) -> None:
    samples, expected, events = _record_imu(imu_uri, seconds)
    assert len(samples) > 0.9 * expected * seconds, f"{len(samples)} samples in {seconds} s"
    t = np.array([s.t_sample_ns for s in samples], dtype=np.int64)
    recv = np.array([s.t_recv_ns for s in samples], dtype=np.int64)
    seq = np.array([s.seq for s in samples])
    # order: strictly increasing stamps and sequence numbers, no sample stamped after receipt
    assert np.all(np.diff(t) > 0) and np.all(np.diff(seq) > 0)
    assert np.all(t <= recv)
    # rate within 2 % of nominal (a chip's clock is good to ~1 %)
    rate = (len(t) - 1) / ((t[-1] - t[0]) / 1e9)
    assert abs(rate / expected - 1) < 0.02, f"{rate:.2f} Hz vs {expected:g} Hz"
    # jitter: stamps about a straight line fit (sample index -> time), RMS under 1 ms and
    # never more than 2 sample periods off
    k = seq - seq[0]
    fit = np.polyfit(k, t.astype(np.float64), 1)
    resid = t - np.polyval(fit, k)
    assert np.sqrt(np.mean(resid**2)) < 1e6
    assert np.max(np.abs(resid)) < 2e9 / expected
    # latency from measurement to the host: p99 under 50 ms
    assert np.percentile(recv - t, 99) < 50e6
    # at rest: |acc| = g within 0.3 m/s^2, gyro under 2 deg/s, field of the Earth
    acc = np.linalg.norm([s.acc_mps2 for s in samples], axis=1)
    assert abs(float(np.median(acc)) - GRAVITY_MPS2) < 0.3, f"|acc| = {np.median(acc):.3f}"
    gyro = np.linalg.norm([s.gyro_rps for s in samples], axis=1)
    assert np.degrees(np.median(gyro)) < 2.0
    fresh = [s for s in samples if not s.flags & SampleFlags.MAG_STALE]
    assert fresh, "no fresh magnetometer data"
    mag = np.linalg.norm([s.mag_ut for s in fresh], axis=1)
    assert 20.0 < float(np.median(mag)) < 70.0
    assert not [e for e in events if e.kind in (EventKind.DROPS, EventKind.DISCONNECTED)]


def test_camera_rate_order_and_clock(camera_uri: str, seconds: float) -> None:
    cam = open_camera(camera_uri)
    frames: list[Frame] = []
    with cam:
        cam.read(2.0)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            f = cam.read(1.0)
            if f is not None:
                frames.append(f)
        events = cam.poll_events()
    full = [f for f in frames if f.field in ("frame", "top")]
    t = np.array([f.t_sample_ns for f in full], dtype=np.int64)
    assert len(full) > 0.9 * CAMERA_RATE_HZ * seconds
    assert np.all(np.diff([f.t_sample_ns for f in frames]) > 0)
    fps = (len(t) - 1) / ((t[-1] - t[0]) / 1e9)
    assert abs(fps - CAMERA_RATE_HZ) < 0.5, f"{fps:.2f} fps"
    # buffer times on the host clock: a frame is received within 200 ms of its stamp
    lag = np.array([f.t_recv_ns - f.t_sample_ns for f in full])
    assert np.all(lag > -5e6) and np.percentile(lag, 99) < 200e6
    drops = sum(int(e.data.get("dropped", 0)) for e in events if e.kind is EventKind.DROPS)
    assert drops <= 0.01 * len(full)
