"""Replay backends through the driver registry: the same samples and frames come back."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import DeviceNotFound, DriverError
from drivers.registry import open_camera, open_imu
from edge.recorder import Recorder, RecorderConfig
from edge.recorder.synthetic import cctv_frames, frame, imu_sample
from edge.types import SEGMENTS, EventKind, ImuSample

N = 450  # 2 s at 225 Hz


def _same(a: ImuSample, b: ImuSample) -> bool:
    return (a.node, a.seq, a.t_device_us, a.t_sample_ns, a.t_recv_ns, a.acc_raw, a.gyro_raw,
            a.mag_raw, a.temp_c, a.flags) == (b.node, b.seq, b.t_device_us, b.t_sample_ns,
                                              b.t_recv_ns, b.acc_raw, b.gyro_raw, b.mag_raw,
                                              b.temp_c, b.flags) and all(
        np.array_equal(getattr(a, f), getattr(b, f)) for f in ("acc_mps2", "gyro_rps", "mag_ut"))


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, list[ImuSample]],
                                                                list[object]]:
    d = tmp_path_factory.mktemp("replay")
    rec = Recorder(RecorderConfig(directory=d, free_space_floor_bytes=0, video_format="raw",
                                  segment_max_bytes=1_500_000, chunk_size_bytes=64_000))
    rec.start()
    imgs = cctv_frames(3, w=160, h=120)
    t0 = 10**12
    sent: dict[str, list[ImuSample]] = {n: [] for n in SEGMENTS}
    frames = []
    for i in range(N):
        t = t0 + int(i * 1e9 / 225)
        for n in SEGMENTS:
            s = imu_sample(n, i, t)
            sent[n].append(s)
            rec.write_imu(s)
        if i % 9 == 0:
            f = frame("ceiling", i // 9, t, imgs[(i // 9) % 3])
            frames.append(f)
            rec.write_frame(f)
        if i % 100 == 0:
            time.sleep(0.05)
    rec.stop()
    assert len(list(d.glob("*.mcap"))) >= 2  # replay spans segments
    return d, sent, frames


def test_imu_replay_yields_the_recorded_samples(session: tuple) -> None:  # type: ignore[type-arg]
    d, sent, _ = session
    drv = open_imu(f"imu+replay://{d}#left_forearm")
    got: list[ImuSample] = []
    with drv:
        while not drv.eof:
            got += drv.read(0.1)
        events = drv.poll_events()
    assert len(got) == N and all(_same(a, b) for a, b in zip(got, sent["left_forearm"],
                                                             strict=True))
    assert [e.kind for e in events] == [EventKind.CONNECTED, EventKind.DISCONNECTED]
    drv2 = open_imu(f"imu+replay://{d}?batch=1000")
    allsamples: list[ImuSample] = []
    with drv2:
        while not drv2.eof:
            allsamples += drv2.read(0.1)
    assert len(allsamples) == N * len(SEGMENTS)
    t = [s.t_recv_ns for s in allsamples]
    assert t == sorted(t)  # time order across nodes and segments


def test_camera_replay_yields_the_recorded_frames(session: tuple) -> None:  # type: ignore[type-arg]
    d, _, frames = session
    cam = open_camera(f"cam+replay://{d}")
    got = []
    with cam:
        while not cam.eof:
            f = cam.read(0.1)
            if f is not None:
                got.append(f)
    assert len(got) == len(frames)
    for a, b in zip(got, frames, strict=True):
        assert (a.camera, a.seq, a.t_sample_ns, a.t_recv_ns, a.t_device_ns, a.field) == (
            b.camera, b.seq, b.t_sample_ns, b.t_recv_ns, b.t_device_ns, b.field)
        assert np.array_equal(a.image, b.image)  # raw video: bit-exact


def test_realtime_replay_paces_by_receive_time(session: tuple) -> None:  # type: ignore[type-arg]
    d, _, _ = session
    drv = open_imu(f"imu+replay://{d}?realtime=1&speed=4#torso")
    t0 = time.monotonic()
    n = 0
    with drv:
        while not drv.eof:
            n += len(drv.read(0.05))
    took = time.monotonic() - t0
    assert n == N
    assert 0.4 < took < 2.0  # 2 s of log at 4x is 0.5 s


def test_realtime_imu_and_camera_replays_stay_aligned(session: tuple) -> None:  # type: ignore[type-arg]
    """Opened one after the other, an IMU and a camera replay deliver by one shared clock."""
    d, _, _ = session
    cam = open_camera(f"cam+replay://{d}?realtime=1&speed=4")
    imu = open_imu(f"imu+replay://{d}?realtime=1&speed=4#torso")
    lags = []
    with cam, imu:
        f = cam.read(1.0)  # the camera starts pacing first
        assert f is not None
        t_cam_wall, t_cam_log = time.monotonic_ns(), f.t_recv_ns
        time.sleep(0.1)
        while not imu.eof:
            for s in imu.read(0.05):
                # wall time elapsed since that frame vs log time elapsed, at 4x
                lags.append((time.monotonic_ns() - t_cam_wall) - (s.t_recv_ns - t_cam_log) / 4)
    late = np.array(lags[len(lags) // 2:]) / 1e6
    assert np.median(np.abs(late)) < 50, np.median(late)  # ms


def test_bad_replay_uris(session: tuple) -> None:  # type: ignore[type-arg]
    d, _, _ = session
    with pytest.raises(DeviceNotFound, match="no node 'left_foot'.*torso"):
        open_imu(f"imu+replay://{d}#left_foot").open()
    with pytest.raises(DeviceNotFound, match="log not found"):
        open_imu("imu+replay:///nonexistent/x.mcap").open()
    with pytest.raises(DriverError, match="unknown query keys"):
        open_imu("imu+replay:///x.mcap?fast=1")
    with pytest.raises(DriverError, match="speed"):
        open_camera("cam+replay:///x.mcap?speed=0")
